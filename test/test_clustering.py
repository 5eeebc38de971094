"""Tests of csm_ros.solver.topology.clustering (ALGORITHM.md section 4). CPU only, NumPy only."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest

from csm_ros.spec.scene import ClusterSet, ClusteringSpec
from csm_ros.solver.topology.clustering import (
    ClusteringError,
    cluster_particles,
    cluster_particles_with_info,
    cluster_statistics,
    grid_clusters,
    kernel_weights,
)


def _reference_dir() -> Path:
    env = os.environ.get("CSM_REFERENCE_DIR")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[1].parent / "shared" / "reference"


def _box(n: int = 1500, seed: int = 3, size=(1.0, 0.6, 0.4)) -> tuple[np.ndarray, np.ndarray]:
    """Uniform random points in a box [m] with 0.1 kg each."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(0.0, 1.0, size=(n, 3)) * np.asarray(size)
    return p, np.full(n, 0.1)


def _lattice(n: int = 8, spacing: float = 0.1) -> np.ndarray:
    g = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    return g.astype(np.float64) * spacing


def _check_valid(cs: ClusterSet, n: int) -> None:
    assert cs.offsets.dtype == np.int64 and cs.particles.dtype == np.int64
    assert cs.weights.dtype == np.float64
    assert cs.offsets[0] == 0 and cs.offsets[-1] == len(cs.particles) == len(cs.weights)
    counts = np.diff(cs.offsets)
    assert np.all(counts > 0), "empty clusters must be dropped"
    assert np.all(cs.weights > 0.0)
    assert np.all((cs.particles >= 0) & (cs.particles < n))
    for c in range(cs.cluster_count):
        members = cs.particles[cs.offsets[c] : cs.offsets[c + 1]]
        assert np.all(np.diff(members) > 0), "members must be strictly ascending"
    assert np.all(np.bincount(cs.particles, minlength=n) >= 1), "every particle must be covered"


def _brute_force(points, centres, h):
    """Set of (cluster, particle) pairs with |x - c| <= h."""
    d2 = ((centres[:, None, :] - points[None, :, :]) ** 2).sum(axis=2)
    c, p = np.nonzero(d2 <= h * h)
    return set(zip(c.tolist(), p.tolist()))


def _pairs(cs: ClusterSet):
    cid = np.repeat(np.arange(cs.cluster_count), np.diff(cs.offsets))
    return set(zip(cid.tolist(), cs.particles.tolist()))


# ---------------------------------------------------------------------------------- fuzzy


def test_fuzzy_covers_and_overlaps():
    p, m = _box()
    cs, info = cluster_particles_with_info(p, m, ClusteringSpec(n_clusters=20, neighbor_radius=0.25, seed=1))
    _check_valid(cs, len(p))
    stats = cluster_statistics(cs, len(p))
    assert stats["coverage"] == 1.0 and stats["uncovered"] == 0
    assert stats["mean_clusters_per_particle"] > 1.0
    assert stats["clusters"] == 20 == cs.cluster_count
    assert info.iterations >= 5 and info.attempts == 1
    # Final membership is exactly the range query at the final centres.
    assert _pairs(cs) == _brute_force(p, info.centres, info.neighbor_radius)


def test_deterministic_for_seed():
    p, m = _box()
    spec = ClusteringSpec(n_clusters=15, neighbor_radius=0.22, seed=7)
    a = cluster_particles(p, m, spec)
    b = cluster_particles(p, m, spec)
    for x, y in ((a.offsets, b.offsets), (a.particles, b.particles), (a.weights, b.weights)):
        assert np.array_equal(x, y)
    c = cluster_particles(p, m, ClusteringSpec(n_clusters=15, neighbor_radius=0.22, seed=8))
    same = (
        np.array_equal(a.offsets, c.offsets)
        and np.array_equal(a.particles, c.particles)
        and np.array_equal(a.weights, c.weights)
    )
    assert not same


def test_invsq_weights_hand_checked():
    # Two equal particles, one cluster: the centre converges to their midpoint.
    p = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]])
    cs, info = cluster_particles_with_info(p, np.full(2, 0.1), ClusteringSpec(n_clusters=1, neighbor_radius=0.5))
    assert cs.cluster_count == 1
    np.testing.assert_allclose(info.centres[0], [0.05, 0.0, 0.0], atol=1e-12)
    np.testing.assert_array_equal(cs.particles, [0, 1])
    np.testing.assert_allclose(cs.weights, [1.0 / (0.05**2 + 1e-4)] * 2, rtol=1e-10)


def test_box_weights_are_one():
    p, m = _box(600)
    cs = cluster_particles(p, m, ClusteringSpec(n_clusters=8, neighbor_radius=0.3, kernel="box"))
    _check_valid(cs, len(p))
    assert np.all(cs.weights == 1.0)


def test_poly6_and_blend_weights():
    h = 0.3
    d2 = np.array([0.0, 0.01, 0.09])
    poly = 315.0 / (64.0 * math.pi * h**9) * (h * h - d2) ** 3
    np.testing.assert_allclose(kernel_weights(d2, h, "poly6"), poly)
    np.testing.assert_allclose(kernel_weights(d2, h, "blend", 1.5), poly + 1.5)
    np.testing.assert_allclose(kernel_weights(d2, h, "invsq"), 1.0 / (d2 + 1e-4))
    np.testing.assert_array_equal(kernel_weights(d2, h, "box"), np.ones(3))
    # Through the clusterer: weights are the kernel of the distance to the cluster centre.
    p, m = _box(600)
    for kernel in ("poly6", "blend"):
        cs, info = cluster_particles_with_info(
            p, m, ClusteringSpec(n_clusters=8, neighbor_radius=h, kernel=kernel, kernel_weight=1.5)
        )
        _check_valid(cs, len(p))
        cid = np.repeat(np.arange(cs.cluster_count), np.diff(cs.offsets))
        dd = ((p[cs.particles] - info.centres[cid]) ** 2).sum(axis=1)
        np.testing.assert_allclose(cs.weights, kernel_weights(dd, h, kernel, 1.5), rtol=1e-12)


def test_bad_kernel_and_algorithm():
    p, m = _box(50)
    with pytest.raises(ValueError, match="not offered"):
        cluster_particles(p, m, ClusteringSpec(kernel="fcm"))
    with pytest.raises(ValueError):
        cluster_particles(p, m, ClusteringSpec(kernel="gauss"))
    with pytest.raises(ValueError):
        cluster_particles(p, m, ClusteringSpec(algorithm="spectral"))
    with pytest.raises(ValueError):
        cluster_particles(p[:, :2], m, ClusteringSpec())


# ---------------------------------------------------------------------- kmeans / random


def test_kmeans_algorithm():
    p, m = _box()
    cs, info = cluster_particles_with_info(
        p, m, ClusteringSpec(n_clusters=20, neighbor_radius=0.25, algorithm="kmeans", seed=2)
    )
    _check_valid(cs, len(p))
    assert _pairs(cs) == _brute_force(p, info.centres, info.neighbor_radius)
    again = cluster_particles(p, m, ClusteringSpec(n_clusters=20, neighbor_radius=0.25, algorithm="kmeans", seed=2))
    assert np.array_equal(cs.particles, again.particles) and np.array_equal(cs.weights, again.weights)


def test_kmeans_reseeds_empty_clusters():
    # Many duplicated points: plain Lloyd's would empty clusters seeded on duplicates.
    base = np.array([[0.0, 0, 0], [1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]])
    p = np.repeat(base, 10, axis=0) + np.random.default_rng(0).normal(scale=1e-3, size=(40, 3))
    cs, info = cluster_particles_with_info(
        p, np.full(40, 0.1), ClusteringSpec(n_clusters=6, neighbor_radius=0.2, algorithm="kmeans")
    )
    _check_valid(cs, 40)
    assert np.all(np.isfinite(info.centres))


def test_random_algorithm():
    p, m = _box()
    spec = ClusteringSpec(n_clusters=3, neighbor_radius=0.2, algorithm="random", kernel="box", seed=4)
    cs, info = cluster_particles_with_info(p, m, spec)
    _check_valid(cs, len(p))
    assert np.all(cs.weights == 1.0)
    assert cs.cluster_count > 3  # n_clusters is ignored; clusters are seeded until covered
    # Every cluster is centred on one of its own members (the seed particle).
    for c in range(cs.cluster_count):
        members = cs.particles[cs.offsets[c] : cs.offsets[c + 1]]
        assert np.min(((p[members] - info.centres[c]) ** 2).sum(axis=1)) == 0.0
    again = cluster_particles(p, m, spec)
    assert np.array_equal(cs.particles, again.particles)


# -------------------------------------------------------------------------- retry loop


def test_retry_grows_radius():
    p = _lattice(8, 0.1)
    m = np.full(len(p), 0.1)
    spec = ClusteringSpec(n_clusters=8, neighbor_radius=0.05, seed=0)
    cs, info = cluster_particles_with_info(p, m, spec)
    _check_valid(cs, len(p))
    assert info.attempts > 1
    assert info.neighbor_radius == pytest.approx(0.05 * 1.25 ** (info.attempts - 1))
    assert info.n_clusters > 8
    assert spec.neighbor_radius == 0.05  # the caller's spec is not modified


def test_retry_respects_maxima():
    p = _lattice(6, 0.1)
    m = np.full(len(p), 0.1)
    spec = ClusteringSpec(n_clusters=4, neighbor_radius=0.05, n_clusters_max=5, neighbor_radius_max=0.07)
    with pytest.raises(ClusteringError, match="maxima"):
        cluster_particles(p, m, spec)
    # h may keep growing when only n_clusters is capped.
    cs, info = cluster_particles_with_info(p, m, ClusteringSpec(n_clusters=4, neighbor_radius=0.05, n_clusters_max=5))
    _check_valid(cs, len(p))
    assert info.n_clusters == 5


def test_fewer_particles_than_clusters():
    p = np.array([[0.0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1], [0.1, 0.1, 0.1]])
    with pytest.warns(UserWarning, match="clamped"):
        cs, info = cluster_particles_with_info(p, np.full(5, 0.1), ClusteringSpec(n_clusters=10, neighbor_radius=0.12))
    _check_valid(cs, 5)
    assert info.n_clusters == 5


def test_single_particle():
    cs = cluster_particles(np.zeros((1, 3)), np.array([0.1]), ClusteringSpec(n_clusters=1, neighbor_radius=0.1))
    _check_valid(cs, 1)
    assert cs.cluster_count == 1


# ------------------------------------------------------------------------ grid clusters


def test_grid_clusters_cover_and_match_brute_force():
    p, m = _box(3000, seed=5)
    cell = 0.15
    for radius, kernel in ((0.9 * cell, "invsq"), (2.2 * cell, "box")):
        cs = grid_clusters(p, m, cell, radius, kernel, min_members=0)
        _check_valid(cs, len(p))
        # Centres are the centres of the occupied cells.
        lo = p.min(axis=0)
        occ = np.unique(np.floor((p - lo) / cell).astype(np.int64), axis=0)
        centres = lo + (occ + 0.5) * cell
        assert cs.cluster_count == len(centres)
        assert _pairs(cs) == _brute_force(p, centres, radius)
        stats = cluster_statistics(cs, len(p))
        assert stats["mean_clusters_per_particle"] > 1.0
    # invsq weights: 1 / (d^2 + 1e-4) to the cell centre.
    cs = grid_clusters(p, m, cell, 0.9 * cell, "invsq", min_members=0)
    cid = np.repeat(np.arange(cs.cluster_count), np.diff(cs.offsets))
    d2 = ((p[cs.particles] - centres[cid]) ** 2).sum(axis=1)
    np.testing.assert_allclose(cs.weights, 1.0 / (d2 + 1e-4), rtol=1e-12)


def test_grid_clusters_min_members_keeps_coverage():
    p, m = _box(3000, seed=6)
    full = grid_clusters(p, m, 0.15, 0.14, min_members=0)
    pruned = grid_clusters(p, m, 0.15, 0.14, min_members=30)
    _check_valid(pruned, len(p))
    assert pruned.cluster_count <= full.cluster_count


def test_grid_clusters_radius_too_small():
    p, m = _box(2000, seed=7)
    with pytest.raises(ClusteringError):
        grid_clusters(p, m, 0.2, 0.02)


def test_cluster_statistics():
    cs = ClusterSet(
        offsets=np.array([0, 2, 5], dtype=np.int64),
        particles=np.array([0, 1, 1, 2, 3], dtype=np.int64),
        weights=np.ones(5),
    )
    s = cluster_statistics(cs, 5)
    assert s["clusters"] == 2 and s["min_members"] == 2 and s["max_members"] == 3
    assert s["mean_members"] == 2.5 and s["mean_clusters_per_particle"] == 1.0
    assert s["uncovered"] == 1 and s["coverage"] == 0.8


# ------------------------------------------------------------------------ reference heart


def test_reference_heart():
    ref = _reference_dir()
    path = ref / "scenes" / "inputFiles" / "blue_noise" / "heart-bn.txt"
    if not path.is_file():
        pytest.skip(f"reference scenes not found at {ref}: they ship with the CI workspace only")
    p = np.loadtxt(path, dtype=np.float64).reshape(-1, 3)
    assert len(p) == 20132
    m = np.full(len(p), 0.1)
    cs, info = cluster_particles_with_info(p, m, ClusteringSpec(n_clusters=100, neighbor_radius=0.09))
    _check_valid(cs, len(p))
    stats = cluster_statistics(cs, len(p))
    assert 95 <= stats["clusters"] <= 130
    assert stats["coverage"] == 1.0
    assert stats["mean_clusters_per_particle"] > 1.5
