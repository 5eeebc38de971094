"""Connected pieces ("fragments") of the particle-cluster graph and ids that survive fracture.

Two particles are in the same fragment when a chain of clusters, consecutive ones sharing a
particle, links them: the fragments are the connected components of the bipartite
particle-cluster membership graph, found on the graph of the clusters linked by shared
particles. All functions are vectorised NumPy (no Python loop over particles or memberships):
the labels of a loaded scene, and the NumPy oracle of the device labelling and its stable ids
(`kernels/pieces.py`).
"""

from __future__ import annotations

import numpy as np

from csm_ros.solver.topology.topology import Topology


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


def cluster_pieces(topo: Topology, labels: np.ndarray) -> np.ndarray:
    """Root of every cluster's piece: the smallest cluster index with the same fragment label
    (labels: int64 [N] from `label_fragments`) -> int64 [C]; an empty cluster is its own root."""
    C = topo.cluster_count
    offsets = np.asarray(topo.cluster_offsets)
    filled = offsets[1:] > offsets[:-1]
    lab = np.full(C, -1, np.int64)
    lab[filled] = np.asarray(labels)[np.asarray(topo.member_particle)[offsets[:-1][filled]]]
    root = np.arange(C, dtype=np.int64)
    if filled.any():
        first = np.full(int(lab.max()) + 1, C, np.int64)
        np.minimum.at(first, lab[filled], np.flatnonzero(filled))
        root[filled] = first[lab[filled]]
    return root


def initial_pieces(topo: Topology) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Fragment bookkeeping of a fresh topology: (particle fragment ids int32 [N] = the labels,
    cluster_piece int32 [C] (each cluster's piece root), piece_fragment int32 [C] (the id of the
    piece rooted at each root index, 0 elsewhere), next unused id)."""
    labels = label_fragments(topo)
    roots = cluster_pieces(topo, labels)
    table = np.zeros(topo.cluster_count, np.int32)
    offsets = np.asarray(topo.cluster_offsets)
    filled = np.flatnonzero(offsets[1:] > offsets[:-1])
    table[roots[filled]] = labels[np.asarray(topo.member_particle)[offsets[:-1][filled]]]
    count = int(labels.max()) + 1 if len(labels) else 0
    return labels.astype(np.int32), roots.astype(np.int32), table, count


def carry_piece_ids(topo: Topology, cluster_piece: np.ndarray, piece_fragment: np.ndarray, next_id: int
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """The stable-id policy of `kernels/pieces.py`, in NumPy (its test oracle).

    topo: the new (derived) topology; cluster_piece: int [C] the root index each cluster's
    piece had at the previous labelling (carried through the change); piece_fragment: the
    previous root -> id table. A piece claims the id of the old piece of its root (smallest)
    cluster; of several claimants the one with the most particles keeps it (ties: smaller
    root); the others get ``next_id, next_id + 1, ...`` in root order.

    Returns (particle ids int32 [N], new cluster_piece int32 [C], new table int32 [C], next_id).
    """
    labels = label_fragments(topo)
    roots = cluster_pieces(topo, labels)
    C = topo.cluster_count
    offsets = np.asarray(topo.cluster_offsets)
    filled = offsets[1:] > offsets[:-1]
    is_root = filled & (roots == np.arange(C))
    R = np.flatnonzero(is_root)
    size = np.zeros(C, np.int64)
    covered = np.diff(np.asarray(topo.particle_offsets)) > 0
    first_cluster = np.asarray(topo.member_cluster)[np.asarray(topo.particle_members)[
        np.asarray(topo.particle_offsets)[:-1][covered]]]
    np.add.at(size, roots[first_cluster], 1)
    claim = np.asarray(cluster_piece, np.int64)[R]
    order = np.lexsort((R, -size[R], claim))  # by claim, then larger, then smaller root
    win = np.zeros(len(R), bool)
    win[order[np.r_[True, claim[order][1:] != claim[order][:-1]]]] = True
    ids = np.zeros(C, np.int64)
    ids[R[win]] = np.asarray(piece_fragment, np.int64)[claim[win]]
    fresh = R[~win]
    ids[fresh] = next_id + np.arange(len(fresh))
    table = np.zeros(C, np.int32)
    table[R] = ids[R]
    particle = np.zeros(topo.particle_count, np.int32)
    particle[covered] = ids[roots[first_cluster]]
    return particle, roots.astype(np.int32), table, int(next_id + len(fresh))
