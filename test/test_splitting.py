"""Tests of the host-side fracture topology edits (csm_ros.solver.topology.splitting)."""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from csm_ros.solver.topology.splitting import (  # noqa: E402
    Candidate,
    apply_fracture,
    check_topology,
    select_candidates,
)
from csm_ros.solver.topology.topology import Topology  # noqa: E402

SPACING = 0.1  # [m]
KW = dict(outlier_threshold=2.0, max_stretch=0.1, min_cluster_size=4)


def make_bar(nx=12, ny=3, nz=3, width=4, stride=1, seed=None) -> Topology:
    """Grid bar along x; clusters = windows of `width` x-layers every `stride` layers.

    With `seed`, masses and weights are random (smooth), else uniform (box kernel).
    """
    ix, iy, iz = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij")
    pos = SPACING * np.stack([ix.ravel(), iy.ravel(), iz.ravel()], axis=1).astype(np.float64)
    rng = np.random.default_rng(seed) if seed is not None else None
    n = len(pos)
    masses = np.full(n, 0.01) if rng is None else rng.uniform(0.005, 0.015, n)
    offsets, parts, weights = [0], [], []
    for start in range(0, nx - width + 1, stride):
        members = np.flatnonzero((ix.ravel() >= start) & (ix.ravel() < start + width))
        parts.append(members)
        weights.append(np.ones(len(members)) if rng is None else rng.uniform(0.2, 1.0, len(members)))
        offsets.append(offsets[-1] + len(members))
    return Topology(pos, masses, np.zeros(n, np.int32), np.asarray(offsets, np.int64),
                    np.concatenate(parts).astype(np.int64), np.concatenate(weights)).derive()


def make_block(n=(8, 4, 4), radius=0.2, n_random=20, seed=0) -> Topology:
    """Grid block with overlapping box-kernel clusters found by a range query.

    Centres: every other grid point plus `n_random` random points; members: particles with
    max-norm distance <= radius; smooth weights 1 - |d|_2 / (2 radius).
    """
    rng = np.random.default_rng(seed)
    g = np.meshgrid(*[np.arange(k) for k in n], indexing="ij")
    pos = SPACING * np.stack([a.ravel() for a in g], axis=1).astype(np.float64)
    centres = np.concatenate([pos[::2], rng.uniform(pos.min(0), pos.max(0), size=(n_random, 3))])
    offsets, parts, weights = [0], [], []
    for c in centres:
        d = pos - c
        members = np.flatnonzero(np.max(np.abs(d), axis=1) <= radius)
        if len(members) < 4:
            continue
        parts.append(members)
        weights.append(1.0 - np.linalg.norm(d[members], axis=1) / (2 * radius))
        offsets.append(offsets[-1] + len(members))
    masses = rng.uniform(0.5, 1.5, len(pos)) * 1e-3
    return Topology(pos, masses, np.zeros(len(pos), np.int32), np.asarray(offsets, np.int64),
                    np.concatenate(parts).astype(np.int64), np.concatenate(weights)).derive()


def cluster_com(topo: Topology, x: np.ndarray) -> np.ndarray:
    mu = topo.member_mass
    s = np.zeros((topo.cluster_count, 3))
    np.add.at(s, topo.member_cluster, mu[:, None] * x[topo.member_particle])
    return s / topo.cluster_mass[:, None]


def assert_mass(before: float, ch) -> None:
    after = float(ch.topology.masses.sum())
    assert abs(before - (after + ch.removed_mass)) <= 1e-12 * before


def cand(c, n, excess=0.1, stretch=1.3):
    return Candidate(cluster=c, normal=np.asarray(n, np.float64), stretch=stretch, excess=excess)


# ----------------------------------------------------------------------------- one split


@pytest.mark.parametrize("seed", [None, 3])
def test_split_middle_plane(seed):
    topo = make_bar(seed=seed)
    x = topo.rest_positions.copy()
    x[:, 0] *= 1.05  # a little stretch along the bar
    mid = 4  # window of layers 4..7
    com_before = cluster_com(topo, x)
    m0 = topo.masses.sum()
    ch = apply_fracture(topo, x, [cand(mid, [1, 0, 0])], **KW)
    t = ch.topology
    assert check_topology(t, min_cluster_size=4) == []
    assert_mass(m0, ch)
    assert ch.removed_mass == 0.0 and ch.culled_clusters == 0 and ch.outlier_clones == 0
    assert t.cluster_count == topo.cluster_count + 1
    assert t.particle_count > topo.particle_count  # clones made
    assert len(ch.events) == 1 and ch.deferred == [] and ch.skipped == []
    ev = ch.events[0]
    assert ev.cluster == mid and ev.new_cluster == topo.cluster_count
    np.testing.assert_allclose(ev.location, com_before[mid])
    assert ch.split_clusters.tolist() == [[mid, topo.cluster_count]]
    assert ch.fractured_clusters.tolist() == [mid, topo.cluster_count]
    assert ch.cluster_source.tolist() == list(range(topo.cluster_count)) + [mid]
    # old particles keep their index, clones are appended and point at their parents
    np.testing.assert_array_equal(ch.particle_source[:topo.particle_count], np.arange(topo.particle_count))
    xn = x[ch.particle_source]
    # the halves lie on their sides of the plane
    s_c = (xn[t.cluster_members(mid)] - ev.location) @ ev.normal
    s_n = (xn[t.cluster_members(ev.new_cluster)] - ev.location) @ ev.normal
    assert np.all(s_c < 0) and np.all(s_n >= 0)
    assert len(s_c) + len(s_n) == len(topo.cluster_members(mid))
    # every other cluster keeps its members' lineage, mass and COM
    com_after = cluster_com(t, xn)
    for c in range(topo.cluster_count):
        if c == mid:
            continue
        np.testing.assert_array_equal(np.sort(ch.particle_source[t.cluster_members(c)]),
                                      np.sort(topo.cluster_members(c)))
        np.testing.assert_allclose(com_after[c], com_before[c], rtol=0, atol=1e-14)
        np.testing.assert_allclose(t.cluster_mass[c], topo.cluster_mass[c], rtol=1e-12)
    # the crack propagates: an original member of the split cluster is now only in clusters
    # whose COM is on its side; its clone (same position) only in clusters on the other side
    side_p = ((xn - ev.location) @ ev.normal) >= 0
    side_c = ((com_after - ev.location) @ ev.normal) >= 0
    in_split = np.isin(ch.particle_source, topo.cluster_members(mid))
    is_clone = np.arange(t.particle_count) >= topo.particle_count
    mp, mc = t.member_particle, t.member_cluster
    k = in_split[mp]
    assert np.all((side_p[mp[k]] == side_c[mc[k]]) != is_clone[mp[k]])
    # rest offsets are recentred
    np.testing.assert_allclose(t.member_rest_offset,
                               t.rest_positions[t.member_particle] - t.cluster_rest_com[t.member_cluster])


def test_clone_mass_split_by_weight():
    topo = make_bar(seed=7)
    x = topo.rest_positions.copy()
    ch = apply_fracture(topo, x, [cand(4, [1, 0, 0])], **KW)
    t = ch.topology
    N = topo.particle_count
    clones = np.arange(N, t.particle_count)
    parents = ch.particle_source[clones]
    # clone mass / parent's original mass == clone's total weight / parent's original weight
    np.testing.assert_allclose(t.masses[clones] / topo.masses[parents],
                               t.particle_total_weight[clones] / topo.particle_total_weight[parents], rtol=1e-12)
    np.testing.assert_allclose(t.masses[parents] + t.masses[clones], topo.masses[parents], rtol=1e-14)
    # effective masses of memberships are unchanged (same multiset per cluster)
    for c in range(topo.cluster_count):
        if c != 4:
            np.testing.assert_allclose(np.sort(t.member_mass[t.cluster_offsets[c]:t.cluster_offsets[c + 1]]),
                                       np.sort(topo.member_mass[topo.cluster_offsets[c]:topo.cluster_offsets[c + 1]]),
                                       rtol=1e-12)


# ----------------------------------------------------------------------------- long random runs


@pytest.mark.parametrize("seed", [0, 1])
def test_random_splits_keep_invariants(seed):
    rng = np.random.default_rng(seed)
    topo = make_block(seed=seed)
    assert check_topology(topo) == []
    x = topo.rest_positions.copy()
    n_events = n_outliers = 0
    for step in range(150):
        if topo.cluster_count == 0:
            break
        noise = 0.02 if step % 10 == 0 else 0.002
        x = x + rng.normal(scale=noise * SPACING, size=x.shape)
        if step % 7 == 3:  # fling a few particles away: exercises the outlier pass
            fl = rng.integers(0, len(x), size=3)
            x[fl] += rng.normal(scale=3 * SPACING, size=(3, 3))
        k = int(rng.integers(1, 6))
        cs = rng.integers(0, topo.cluster_count, size=k)
        cands = [cand(int(c), rng.normal(size=3), excess=float(rng.uniform(0, 1))) for c in cs]
        m0 = float(topo.masses.sum())
        ch = apply_fracture(topo, x, cands, **KW)
        errs = check_topology(ch.topology, min_cluster_size=KW["min_cluster_size"])
        assert errs == [], (step, errs)
        assert np.all(ch.topology.cluster_rank >= 2)
        assert_mass(m0, ch)
        assert len(ch.particle_source) == ch.topology.particle_count
        assert len(ch.cluster_source) == ch.topology.cluster_count
        assert np.all((ch.particle_source >= 0) & (ch.particle_source < topo.particle_count))
        assert np.all((ch.cluster_source >= 0) & (ch.cluster_source < topo.cluster_count))
        if step % 15 == 0:  # input order does not matter
            rev = apply_fracture(topo, x, cands[::-1], **KW)
            np.testing.assert_array_equal(rev.topology.member_particle, ch.topology.member_particle)
            np.testing.assert_array_equal(rev.topology.masses, ch.topology.masses)
        chosen, deferred = select_candidates(topo, cands)
        assert sorted(ch.deferred) == sorted(deferred)
        assert len(ch.events) + len(ch.skipped) == len(chosen)
        n_events += len(ch.events)
        n_outliers += ch.outlier_clones
        x = x[ch.particle_source]
        topo = ch.topology
    assert n_events > 100 and n_outliers > 5


# ----------------------------------------------------------------------------- selection


def test_selection_deterministic_and_conflict_free():
    topo = make_bar(nx=20, width=4, stride=2)
    rng = np.random.default_rng(1)
    cands = [cand(int(c), [1, 0, 0], excess=float(e))
             for c, e in zip(range(topo.cluster_count), rng.choice([0.1, 0.2, 0.3], topo.cluster_count))]
    cands.append(cand(3, [0, 1, 0], excess=0.05))  # a lower duplicate of cluster 3
    ref_chosen, ref_deferred = select_candidates(topo, cands)
    for _ in range(10):
        perm = [cands[i] for i in rng.permutation(len(cands))]
        chosen, deferred = select_candidates(topo, perm)
        assert [c.cluster for c in chosen] == [c.cluster for c in ref_chosen]
        assert [tuple(c.normal) for c in chosen] == [tuple(c.normal) for c in ref_chosen]
        assert deferred == ref_deferred
    # order: decreasing excess, ties by cluster id
    keys = [(-c.excess, c.cluster) for c in ref_chosen]
    assert keys == sorted(keys)
    # chosen clusters are pairwise particle-disjoint
    seen = np.zeros(topo.particle_count, bool)
    for c in ref_chosen:
        mem = topo.cluster_members(c.cluster)
        assert not seen[mem].any()
        seen[mem] = True
    # every deferred cluster conflicts with a chosen one of higher priority
    prio = {c.cluster: (-c.excess, c.cluster) for c in ref_chosen}
    exc = {}
    for c in cands:
        exc.setdefault(c.cluster, max(c.excess, exc.get(c.cluster, -1)))
    for d in ref_deferred:
        mem = topo.cluster_members(d)
        assert any(np.intersect1d(mem, topo.cluster_members(c)).size and prio[c] < (-exc[d], d) for c in prio)
    assert set(ref_deferred).isdisjoint(prio)
    assert len(ref_deferred) + len(ref_chosen) == topo.cluster_count


def test_conflicting_candidates_deferred_and_order_independent():
    topo = make_bar(nx=16, width=4, stride=1, seed=2)
    x = topo.rest_positions * np.array([1.1, 1.0, 1.0])
    cands = [cand(2, [1, 0, 0], 0.3), cand(3, [1, 0, 0], 0.5), cand(9, [1, 0.1, 0], 0.3),
             cand(6, [1, 0, 0], 0.3)]
    a = apply_fracture(topo, x, cands, **KW)
    b = apply_fracture(topo, x, cands[::-1], **KW)
    assert a.deferred == b.deferred == [2, 6]
    assert [e.cluster for e in a.events] == [3, 9]
    for name in ("member_particle", "member_weight", "masses", "cluster_offsets"):
        np.testing.assert_array_equal(getattr(a.topology, name), getattr(b.topology, name))
    np.testing.assert_array_equal(a.particle_source, b.particle_source)


def test_invalid_cluster_raises():
    topo = make_bar()
    with pytest.raises(ValueError):
        select_candidates(topo, [cand(topo.cluster_count, [1, 0, 0])])


# ----------------------------------------------------------------------------- skips


def test_empty_side_and_bad_normal_skipped():
    topo = make_bar()
    x = topo.rest_positions.copy()
    c = 2
    x[topo.cluster_members(c)] = 0.0  # collapsed: every member lies on the plane (side >= 0)
    ch = apply_fracture(topo, x, [cand(c, [1, 0, 0])], **{**KW, "outlier_threshold": 0.0})
    assert ch.events == [] and ch.skipped == [c]
    assert ch.topology.cluster_count == topo.cluster_count
    assert ch.topology.particle_count == topo.particle_count
    ch = apply_fracture(topo, topo.rest_positions, [cand(2, [0, 0, 0]), cand(7, [np.nan, 1, 0])], **KW)
    assert ch.events == [] and sorted(ch.skipped) == [2, 7]
    np.testing.assert_array_equal(ch.topology.member_particle, topo.member_particle)


def test_no_candidates_is_identity_on_clean_topology():
    topo = make_bar(seed=4)
    ch = apply_fracture(topo, topo.rest_positions, [], **KW)
    t = ch.topology
    for name in ("masses", "member_particle", "member_weight", "cluster_offsets", "member_rest_offset"):
        np.testing.assert_array_equal(getattr(t, name), getattr(topo, name))
    assert ch.split_clusters.shape == (0, 2) and not ch.capacity_exhausted


# ----------------------------------------------------------------------------- capacity


def test_capacity_exhaustion_graceful():
    topo = make_bar(nx=16)
    x = topo.rest_positions * np.array([1.1, 1.0, 1.0])
    cands = [cand(3, [1, 0, 0], 0.5), cand(9, [1, 0, 0], 0.3)]
    full = apply_fracture(topo, x, cands, **KW)
    assert len(full.events) == 2
    n1 = apply_fracture(topo, x, cands[:1], **KW).topology.particle_count
    # no room for any clone
    ch = apply_fracture(topo, x, cands, particle_capacity=topo.particle_count, **KW)
    assert ch.capacity_exhausted and ch.events == [] and ch.deferred == [3, 9]
    assert check_topology(ch.topology) == []
    # room for the first split only
    ch = apply_fracture(topo, x, cands, particle_capacity=n1, **KW)
    assert ch.capacity_exhausted and [e.cluster for e in ch.events] == [3] and ch.deferred == [9]
    assert ch.topology.particle_count <= n1
    # cluster capacity
    ch = apply_fracture(topo, x, cands, cluster_capacity=topo.cluster_count + 1, **KW)
    assert ch.capacity_exhausted and len(ch.events) == 1 and ch.deferred == [9]
    assert ch.topology.cluster_count <= topo.cluster_count + 1
    # enough room: not exhausted
    ch = apply_fracture(topo, x, cands, particle_capacity=10**6, cluster_capacity=10**6, **KW)
    assert not ch.capacity_exhausted and len(ch.events) == 2


# ----------------------------------------------------------------------------- outliers, culling


def test_outlier_cloned_with_weight_share():
    topo = make_bar(seed=5)
    x = topo.rest_positions.copy()
    # a particle of layer 5 (in clusters 2..5) moved far away
    p = int(np.flatnonzero(np.isclose(topo.rest_positions[:, 0], 0.5))[4])
    x[p] += np.array([0.0, 0.5, 0.0])
    m0 = topo.masses.sum()
    ch = apply_fracture(topo, x, [], **KW)
    t = ch.topology
    assert check_topology(t) == []
    assert_mass(m0, ch)
    n_p = topo.particle_offsets[p + 1] - topo.particle_offsets[p]
    assert n_p == 4
    # all four memberships are outliers: three clones, the original keeps its last cluster
    assert ch.outlier_clones == 3
    clones = np.flatnonzero(ch.particle_source == p)
    assert len(clones) == 4 and clones[0] == p
    mems_p = topo.particle_members[topo.particle_offsets[p]:topo.particle_offsets[p + 1]]
    last_cluster = topo.member_cluster[mems_p].max()
    kept = t.member_cluster[t.particle_members[t.particle_offsets[p]:t.particle_offsets[p + 1]]]
    assert kept.tolist() == [last_cluster]
    np.testing.assert_allclose(np.sort(t.masses[clones]), np.sort(topo.member_mass[mems_p]), rtol=1e-12)
    assert np.all(np.diff(t.particle_offsets)[clones] == 1)


def test_culling_and_lonely_removal():
    topo = make_bar()
    N = topo.particle_count
    # add: a 3-member cluster of 3 new particles, a collinear (rank 1) 5-member cluster of 5
    # new particles, and a 4-member cluster sharing 2 particles with the bar plus 2 new ones
    # that is culled only for size 5.
    extra = np.array([[5.0, 0, 0], [5.1, 0, 0], [5.2, 1, 0]]
                     + [[7.0 + 0.1 * k, 0, 0] for k in range(5)]
                     + [[0.0, 0, 5.0], [0.1, 0, 5.0]])
    pos = np.concatenate([topo.rest_positions, extra])
    masses = np.concatenate([topo.masses, np.full(len(extra), 0.02)])
    tiny = np.arange(N, N + 3)
    line = np.arange(N + 3, N + 8)
    shared = np.array([0, 1, N + 8, N + 9])
    parts = np.concatenate([topo.member_particle, tiny, line, shared])
    offs = np.concatenate([topo.cluster_offsets, topo.membership_count + np.cumsum([3, 5, 4])])
    big = Topology(pos, masses, np.zeros(len(pos), np.int32), offs.astype(np.int64), parts.astype(np.int64),
                   np.ones(len(parts))).derive()
    assert check_topology(big) == []
    assert big.cluster_rank[-2] == 1
    m0 = big.masses.sum()
    C = big.cluster_count
    # clusters as accepted are never culled, whatever the minimum size: nothing changes
    ch = apply_fracture(big, pos, [], outlier_threshold=2.0, max_stretch=0.1, min_cluster_size=5)
    assert ch.culled_clusters == 0 and ch.removed_particles == 0
    assert ch.topology.cluster_count == C
    # splitting the 4-member cluster (x = 0.0 | 0.1 at z = 0, 5) makes halves of 2: both culled,
    # its two own particles are left in no cluster and removed
    sx = pos[shared].mean(axis=0)
    ch = apply_fracture(big, pos, [cand(C - 1, [1, 0, 0])], outlier_threshold=2.0, max_stretch=0.1,
                        min_cluster_size=4)
    assert ch.culled_clusters == 2 and ch.removed_particles >= 2
    assert_mass(m0, ch)
    assert check_topology(ch.topology) == []
    assert N + 8 not in ch.particle_source and N + 9 not in ch.particle_source
    assert ch.topology.cluster_count == C - 1
    # halves of the collinear cluster have a rank < 2: culled at any size
    ch = apply_fracture(big, pos, [cand(C - 2, [1, 0, 0])], outlier_threshold=2.0, max_stretch=0.1,
                        min_cluster_size=1)
    assert ch.culled_clusters == 2 and ch.removed_particles >= 4
    assert_mass(m0, ch)
    assert sx is not None


def test_split_halves_culled_report_minus_one():
    topo = make_bar(nx=8, ny=2, nz=2, width=4)  # 5 clusters of 16 members
    x = topo.rest_positions.copy()
    m0 = topo.masses.sum()
    # the effective-mass COM is at x = 0.092 m (layer 0 belongs only to cluster 0): the halves
    # have 4 and 12 members, both < 13, and are culled; the other clusters survive
    com = cluster_com(topo, x)[0]
    ch = apply_fracture(topo, x, [cand(0, [1, 0, 0])], outlier_threshold=2.0, max_stretch=0.1,
                        min_cluster_size=13)
    assert check_topology(ch.topology, min_cluster_size=13) == []
    assert ch.topology.cluster_count == topo.cluster_count - 1
    assert ch.split_clusters.tolist() == [[-1, -1]]
    assert ch.events[0].cluster == -1 and ch.events[0].new_cluster == -1
    assert ch.fractured_clusters.size == 0
    np.testing.assert_allclose(ch.events[0].location, com)
    assert ch.removed_particles > 0
    assert_mass(m0, ch)


def test_fast_host_helpers_give_numpys_results():
    """`stable_argsort` (radix sort on 16-bit keys) and `column_norms` are bit-for-bit drop-in
    replacements of ``np.argsort(kind="stable")`` and ``np.linalg.norm(axis=1)``; `segment_sums`,
    `weighted_means` and `member_columns` give the per-cluster sums and means of a weighted
    ``bincount`` to round-off (pairwise instead of in-order sums), 0 for empty clusters."""
    from csm_ros.solver.topology.topology import column_norms, member_columns, segment_sums, stable_argsort, weighted_means

    rng = np.random.default_rng(4)
    for bound in (7, 1 << 16, 70000):  # 16-bit keys, the largest 16-bit bound, wider keys
        keys = rng.integers(0, bound, 20000)
        np.testing.assert_array_equal(stable_argsort(keys, bound), np.argsort(keys, kind="stable"))
    a = rng.normal(size=(5000, 3)) * 10.0 ** rng.integers(-6, 3, size=(5000, 1))
    np.testing.assert_array_equal(column_norms(a.T), np.linalg.norm(a, axis=1))
    # CSR slices with empty clusters at the start, in the middle and at the end
    counts = rng.integers(0, 40, 60)
    counts[[0, 17, 59]] = 0
    offsets = np.concatenate([[0], np.cumsum(counts)])
    cluster = np.repeat(np.arange(60), counts)
    member_particle = rng.integers(0, 300, int(offsets[-1]))
    points, weight = rng.normal(size=(300, 3)), rng.random(int(offsets[-1]))
    sums = segment_sums(weight, offsets)
    np.testing.assert_allclose(sums, np.bincount(cluster, weights=weight, minlength=60), rtol=1e-13)
    assert sums[0] == sums[17] == sums[59] == 0.0
    np.testing.assert_array_equal(segment_sums(weight, offsets, np.maximum)[counts > 0],
                                  [weight[cluster == c].max() for c in np.flatnonzero(counts > 0)])
    cols = member_columns(points, member_particle)
    np.testing.assert_array_equal(cols, points[member_particle].T)
    means = weighted_means(cols, weight, offsets)
    for c in (1, 30, 58):
        w = weight[cluster == c]
        np.testing.assert_allclose(means[c], (w[:, None] * points[member_particle[cluster == c]]).sum(0) / w.sum(),
                                   rtol=1e-12)
    np.testing.assert_array_equal(means[[0, 17, 59]], 0.0)
