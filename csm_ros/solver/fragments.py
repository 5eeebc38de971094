"""Connected pieces ("fragments") of the particle-cluster graph and ids that survive fracture.

Two particles are in the same fragment when a chain of clusters, consecutive ones sharing a
particle, links them: the fragments are the connected components of the bipartite
particle-cluster membership graph, found on the graph of the clusters linked by shared
particles. All functions are vectorised NumPy (no Python loop over particles or memberships).
"""

from __future__ import annotations

import numpy as np

from .topology import Topology


def _compress(parent: np.ndarray) -> np.ndarray:
    """Pointer jumping until every node points at its tree's root."""
    while True:
        grand = parent[parent]
        if np.array_equal(grand, parent):
            return parent
        parent = grand


#: Up to this many clusters, the cluster links are deduplicated in a C x C mask, beyond it by a sort.
_MASK_CLUSTERS = 2048


def _cluster_links(topo: Topology) -> tuple[np.ndarray, np.ndarray]:
    """Pairs of clusters (a < b, no repeats) that share a particle: int64 [E] each."""
    C = topo.cluster_count
    off = np.asarray(topo.particle_offsets)
    K = int(off[-1])
    if K < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    # the clusters of each particle are consecutive in the particle -> membership CSR: link
    # each to the next one of the same particle
    cl = np.asarray(topo.member_cluster, np.int64).take(topo.particle_members)
    a, b = cl[:-1], cl[1:]
    key = np.minimum(a, b) * C + np.maximum(a, b)
    starts = off[1:-1]
    key[starts[(starts > 0) & (starts < K)] - 1] = 0  # a pair across two particles: the self-link (0, 0)
    if C <= _MASK_CLUSTERS:
        mask = np.zeros(C * C, bool)
        mask[key] = True
        key = np.flatnonzero(mask)
    else:
        key = np.unique(key)
    lo, hi = key // C, key % C
    keep = lo != hi
    return lo[keep], hi[keep]


def label_fragments(topo: Topology) -> np.ndarray:
    """Fragment label of every particle: int64 [N], labels 0..F-1 (a derived `Topology`).

    The clusters that share a particle are linked; union-find over those links (min-root hooking
    and pointer jumping over the C clusters, not the N + C nodes of the membership graph) gives
    each cluster its component, and a particle takes the component of its clusters. Labels are
    deterministic: fragments are numbered in increasing order of their smallest particle index
    (the fragment of particle 0 is 0). A particle in no cluster is a fragment of its own.
    """
    N, C = topo.particle_count, topo.cluster_count
    if N == 0:
        return np.zeros(0, np.int64)
    u, v = _cluster_links(topo)
    # Invariant parent[k] <= k: trees only hook a larger root under a smaller one, so no
    # cycles form and the root of a finished component is its smallest cluster.
    parent = np.arange(C, dtype=np.int64)
    while len(u):
        parent = _compress(parent)
        pu, pv = parent[u], parent[v]
        diff = pu != pv
        if not diff.any():
            break
        u, v, pu, pv = u[diff], v[diff], pu[diff], pv[diff]
        np.minimum.at(parent, np.maximum(pu, pv), np.minimum(pu, pv))
    # the smallest particle of each component: over its clusters' smallest members
    offsets = np.asarray(topo.cluster_offsets)
    members = np.asarray(topo.member_particle, np.int64)
    counts = np.diff(offsets)
    first_of_cluster = np.full(C, N, np.int64)
    filled = np.flatnonzero(counts > 0)
    if len(filled):
        first_of_cluster[filled] = np.minimum.reduceat(members, offsets[:-1][filled])
    first_of_root = np.full(C, N, np.int64)
    np.minimum.at(first_of_root, parent, first_of_cluster)
    # each particle's fragment, named by its smallest particle (a particle in no cluster: itself)
    p_off = np.asarray(topo.particle_offsets)
    covered = p_off[1:] > p_off[:-1]
    first = np.arange(N, dtype=np.int64)
    first_cluster = np.asarray(topo.member_cluster, np.int64).take(
        np.asarray(topo.particle_members)[p_off[:-1][covered]])
    first[covered] = first_of_root.take(parent.take(first_cluster))
    is_first = np.zeros(N, bool)
    is_first[first] = True
    rank = np.cumsum(is_first) - 1
    return rank.take(first).astype(np.int64)


def stable_fragment_ids(
    old_ids: np.ndarray,
    particle_source: np.ndarray,
    new_labels: np.ndarray,
    next_id: int,
) -> tuple[np.ndarray, int]:
    """Carry fragment ids across a topology change.

    Args:
        old_ids: int64 [N_old] fragment id of every old particle (negative: none).
        particle_source: int64 [N_new] old particle each new particle came from (negative: none).
        new_labels: int64 [N_new] fragment labels of the new topology (`label_fragments`).
        next_id: first unused id.

    Each new fragment claims the old id carried by most of its particles (ties: smaller id).
    When several fragments claim the same old id, the one with the most particles carrying it
    keeps it (ties: larger fragment, then smaller label); every other fragment gets a fresh id
    ``next_id, next_id + 1, ...`` in increasing label order. Fresh ids start at
    max(next_id, max(old_ids) + 1) so they never collide with an old id.

    Returns (int64 [N_new] id per new particle, updated next_id).
    """
    old_ids = np.asarray(old_ids, np.int64)
    src = np.asarray(particle_source, np.int64)
    lab = np.asarray(new_labels, np.int64)
    n_new = len(lab)
    next_id = int(next_id)
    if len(old_ids):
        next_id = max(next_id, int(old_ids.max()) + 1)
    if n_new == 0:
        return np.zeros(0, np.int64), next_id
    F = int(lab.max()) + 1
    size = np.bincount(lab, minlength=F)
    valid = (src >= 0) & (src < len(old_ids))
    L = lab[valid]
    oid = old_ids[src[valid]]
    L, oid = L[oid >= 0], oid[oid >= 0]
    comp_id = np.full(F, -1, np.int64)
    if len(L):
        # (label, old id) pairs as one int64 key: a 1-D unique, much faster than unique(axis=0)
        span = int(oid.max()) + 1
        keys, cnt = np.unique(L * span + oid, return_counts=True)
        pairs = np.stack([keys // span, keys % span], axis=1)
        # claim of each fragment: its most frequent old id (ties: smaller id)
        o = np.lexsort((pairs[:, 1], -cnt, pairs[:, 0]))
        pairs, cnt = pairs[o], cnt[o]
        first = np.r_[True, pairs[1:, 0] != pairs[:-1, 0]]
        cl_L, cl_id, cl_cnt = pairs[first, 0], pairs[first, 1], cnt[first]
        # one winner per claimed id: most particles carrying it, then size, then label
        o = np.lexsort((cl_L, -size[cl_L], -cl_cnt, cl_id))
        cl_L, cl_id = cl_L[o], cl_id[o]
        win = np.r_[True, cl_id[1:] != cl_id[:-1]]
        comp_id[cl_L[win]] = cl_id[win]
    fresh = np.flatnonzero((comp_id < 0) & (size > 0))
    comp_id[fresh] = next_id + np.arange(len(fresh), dtype=np.int64)
    next_id += len(fresh)
    return comp_id[lab], next_id
