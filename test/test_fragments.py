"""Tests of fragment labelling and stable fragment ids (csm_ros.solver.topology.fragments)."""

from __future__ import annotations

import os
import sys
from collections import deque

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from csm_ros.solver.topology.fragments import carry_piece_ids, initial_pieces, label_fragments  # noqa: E402
from csm_ros.solver.topology.splitting import Candidate, apply_fracture, check_topology  # noqa: E402
from csm_ros.solver.topology.topology import Topology  # noqa: E402

SPACING = 0.1  # [m]
KW = dict(outlier_threshold=2.0, max_stretch=0.1, min_cluster_size=4)


def make_bar(nx=12, ny=3, nz=3, width=4, stride=1, x0=0.0) -> Topology:
    """Grid bar along x, uniform masses; clusters = windows of `width` x-layers (box kernel)."""
    ix, iy, iz = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij")
    pos = SPACING * np.stack([ix.ravel(), iy.ravel(), iz.ravel()], axis=1).astype(np.float64)
    pos[:, 0] += x0
    offsets, parts = [0], []
    for start in range(0, nx - width + 1, stride):
        members = np.flatnonzero((ix.ravel() >= start) & (ix.ravel() < start + width))
        parts.append(members)
        offsets.append(offsets[-1] + len(members))
    parts = np.concatenate(parts).astype(np.int64)
    return Topology(pos, np.full(len(pos), 0.01), np.zeros(len(pos), np.int32), np.asarray(offsets, np.int64),
                    parts, np.ones(len(parts))).derive()


def concat(a: Topology, b: Topology, extra_free: int = 0) -> Topology:
    """Two topologies side by side (b's particles after a's), plus free particles."""
    pos = np.concatenate([a.rest_positions, b.rest_positions, np.zeros((extra_free, 3))])
    mass = np.concatenate([a.masses, b.masses, np.full(extra_free, 0.01)])
    offs = np.concatenate([a.cluster_offsets, b.cluster_offsets[1:] + a.membership_count])
    parts = np.concatenate([a.member_particle, b.member_particle + a.particle_count])
    return Topology(pos, mass, np.zeros(len(pos), np.int32), offs, parts,
                    np.concatenate([a.member_weight, b.member_weight])).derive()


def bfs_labels(topo: Topology) -> np.ndarray:
    """Reference: breadth-first search over the bipartite graph, labels by smallest particle."""
    N = topo.particle_count
    lab = np.full(N, -1)
    nxt = 0
    for s in range(N):
        if lab[s] >= 0:
            continue
        lab[s] = nxt
        queue = deque([s])
        seen_c = set()
        while queue:
            p = queue.popleft()
            for m in topo.particle_members[topo.particle_offsets[p]:topo.particle_offsets[p + 1]]:
                c = int(topo.member_cluster[m])
                if c in seen_c:
                    continue
                seen_c.add(c)
                for j in topo.cluster_members(c):
                    if lab[j] < 0:
                        lab[j] = nxt
                        queue.append(j)
        nxt += 1
    return lab


def test_single_bar_one_fragment():
    assert np.all(label_fragments(make_bar()) == 0)


def test_disjoint_pieces_and_free_particle():
    t = concat(make_bar(nx=6), make_bar(nx=8, x0=5.0), extra_free=2)
    lab = label_fragments(t)
    n1 = 6 * 9
    assert lab.dtype == np.int64
    assert np.all(lab[:n1] == 0) and np.all(lab[n1:n1 + 72] == 1)
    assert lab[-2:].tolist() == [2, 3]


@pytest.mark.parametrize("mask_clusters", [2048, 0], ids=["mask", "sort"])
def test_labels_match_bfs_on_random_graphs(monkeypatch, mask_clusters):
    """Both ways of deduplicating the cluster links (a C x C mask, a sort for many clusters)."""
    import csm_ros.solver.topology.fragments as fragments

    monkeypatch.setattr(fragments, "_MASK_CLUSTERS", mask_clusters)
    rng = np.random.default_rng(0)
    for trial in range(20):
        N, C = int(rng.integers(5, 200)), int(rng.integers(1, 60))
        sizes = rng.integers(1, 5, C)
        parts = np.concatenate([rng.choice(N, s, replace=False) for s in sizes]).astype(np.int64)
        offs = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        t = Topology(rng.normal(size=(N, 3)), np.ones(N), np.zeros(N, np.int32), offs, parts,
                     np.ones(len(parts))).derive()
        np.testing.assert_array_equal(label_fragments(t), bfs_labels(t))


def test_long_chain_with_scrambled_indices():
    # a chain whose particle order is scrambled (worst case for naive propagation)
    rng = np.random.default_rng(3)
    N = 3000
    perm = rng.permutation(N)
    parts = np.stack([perm[:-1], perm[1:]], axis=1).ravel().astype(np.int64)
    offs = np.arange(0, len(parts) + 1, 2, dtype=np.int64)
    t = Topology(np.zeros((N, 3)), np.ones(N), np.zeros(N, np.int32), offs, parts, np.ones(len(parts))).derive()
    assert np.all(label_fragments(t) == 0)


def _cut(topo, cluster):
    ch = apply_fracture(topo, topo.rest_positions, [Candidate(cluster, np.array([1.0, 0, 0]), 1.3, 0.1)], **KW)
    assert check_topology(ch.topology, min_cluster_size=4) == []
    assert len(ch.events) == 1
    return ch


def test_cut_bar_into_two_fragments():
    topo = make_bar()
    ch = _cut(topo, 4)  # window of layers 4..7; plane at x = 0.55 m
    lab = label_fragments(ch.topology)
    assert lab.max() == 1
    xs = topo.rest_positions[ch.particle_source, 0]
    plane = ch.events[0].location[0]
    assert 0.5 < plane < 0.6
    orig = np.arange(ch.topology.particle_count) < topo.particle_count
    assert np.all(lab[orig & (xs < plane)] == 0) and np.all(lab[orig & (xs > plane)] == 1)
    # the clones sit where their parents are but belong to the other piece
    clones = np.arange(topo.particle_count, ch.topology.particle_count)
    assert len(clones) > 0
    assert np.all((lab[clones] == 0) == (xs[clones] > plane))


def test_stable_ids_larger_piece_keeps_id():
    topo = make_bar()
    ids0, piece, table, nxt = initial_pieces(topo)
    assert nxt == 1 and np.all(ids0 == 0)
    ch = _cut(topo, 2)  # plane between layers 3 and 4: left piece smaller
    lab = label_fragments(ch.topology)
    assert lab.max() == 1
    sizes = np.bincount(lab)
    big = int(np.argmax(sizes))
    assert sizes[0] != sizes[1]
    ids, piece, table, nxt = carry_piece_ids(ch.topology, piece[ch.cluster_source], table, nxt)
    assert nxt == 2
    assert np.all(ids[lab == big] == 0) and np.all(ids[lab != big] == 1)
    # cut the larger piece again: ids 0 and 1 survive, the smaller new piece gets 2
    t2 = ch.topology
    right = [c for c in range(t2.cluster_count) if lab[t2.cluster_members(c)[0]] == big]
    mid = right[len(right) // 2]
    ch2 = apply_fracture(t2, t2.rest_positions, [Candidate(mid, np.array([1.0, 0, 0]), 1.3, 0.1)], **KW)
    lab2 = label_fragments(ch2.topology)
    assert lab2.max() == 2
    ids2, _, _, nxt2 = carry_piece_ids(ch2.topology, piece[ch2.cluster_source], table, nxt)
    assert nxt2 == 3
    assert set(np.unique(ids2).tolist()) == {0, 1, 2}
    for f in range(3):  # one id per fragment
        assert len(np.unique(ids2[lab2 == f])) == 1
    small_old = ids[ch2.particle_source] == 1
    assert np.all(ids2[small_old] == 1)  # the untouched piece keeps its id


def test_ids_through_random_fracture_run():
    rng = np.random.default_rng(5)
    topo = make_bar(nx=30, ny=2, nz=2)
    x = topo.rest_positions.copy()
    ids, piece, table, nxt = initial_pieces(topo)
    for _ in range(40):
        if topo.cluster_count == 0:
            break
        cs = rng.integers(0, topo.cluster_count, size=2)
        cands = [Candidate(int(c), rng.normal(size=3) + np.array([3.0, 0, 0]), 1.3, float(rng.uniform()))
                 for c in cs]
        ch = apply_fracture(topo, x, cands, **KW)
        topo, x = ch.topology, x[ch.particle_source]
        lab = label_fragments(topo)
        np.testing.assert_array_equal(lab, bfs_labels(topo))
        old = ids[ch.particle_source]
        ids, piece, table, nxt = carry_piece_ids(topo, piece[ch.cluster_source], table, nxt)
        F = int(lab.max()) + 1 if len(lab) else 0
        # the largest piece made of one old fragment's particles keeps that id
        for f in np.unique(old):
            sizes = np.bincount(lab[old == f], minlength=F)
            if (sizes == sizes.max()).sum() == 1 and np.all(old[lab == np.argmax(sizes)] == f):
                assert np.all(ids[lab == np.argmax(sizes)] == f)
        per = [np.unique(ids[lab == f]) for f in range(F)]
        assert all(len(p) == 1 for p in per)
        assert len({int(p[0]) for p in per}) == F
    assert nxt > 3
