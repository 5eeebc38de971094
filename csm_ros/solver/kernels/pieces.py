"""Fragment labels and their stable ids on the device, after a topology change.

Pieces are the connected components of the graph of clusters linked by a shared particle
(`fragments.py` is the NumPy oracle). Union-find over the clusters: every particle hooks the
root of each of its clusters under the smaller root (`atomics.fetch_min`: a real atomic on
the CPU's host threads too, where the hooks split like the other passes), pointer jumping
compresses the trees, and every root search halves the path it walks (each node it passes is
re-pointed to its grandparent: an ancestor, so a tree only gets flatter and stays joined).
The rounds repeat while a hook may have been lost: one that found its root already hooked
elsewhere by another thread (the value `fetch_min` returns is not the root itself; a halving
store can overwrite only such a hook, since a node it re-points is no root any more). A hook
that found its root in place joined the two trees for good, so a round without such a race
has joined every linked pair: one round on one thread. The root of a component is then its
smallest cluster index, whatever the order of the hooks and however many rounds it took, so
the labels do not depend on the device or the thread count.

Stable ids: every cluster carries the root index its piece had at the previous labelling
(`Rows.piece`, halves inherit it from the split cluster), and ``piece_fragment[root]`` is that
piece's fragment id. A new piece claims the id of the old piece of its root cluster; when
several claim one id the largest (most particles, then the smallest root) keeps it and the
others get fresh ids in root order.
"""

import warp as wp

from .active import CLUSTERS, PARTICLES
from .atomics import fetch_add, fetch_min
from .topology_change import LINKING, MULTI_PIECE, NEXT_FRAGMENT, PIECES, Members, Rows, Work


@wp.struct
class PieceWork:
    """Scratch of the labelling (cluster capacity)."""

    link: wp.array(dtype=int)
    size: wp.array(dtype=int)
    best_size: wp.array(dtype=int)
    best_root: wp.array(dtype=int)
    fresh: wp.array(dtype=int)
    fresh_rank: wp.array(dtype=int)
    table: wp.array(dtype=int)


@wp.func
def find_root(link: wp.array(dtype=int), c: int):
    r = c
    while link[r] != r:
        up = link[link[r]]
        link[r] = up
        r = up
    return r


@wp.kernel
def link_init(t: Members, r: Rows, g: PieceWork, w: Work):
    """Per live cluster: its own root, no size, no fresh id; the claim slots the roots will
    read (at the old piece index, `Rows.piece`) cleared; row 0 starts the loop's counters."""
    c = wp.tid()
    if c >= wp.max(t.active[CLUSTERS], 1):
        return
    if c == 0:
        w.counters[LINKING] = 1
        w.counters[PIECES] = 0
    if c >= t.active[CLUSTERS]:
        return
    g.link[c] = c
    g.size[c] = 0
    g.fresh[c] = 0
    old = r.piece[c]  # (several clusters of one old piece write the same values)
    g.best_size[old] = 0
    g.best_root[old] = 2147483647


@wp.kernel
def link_round_start(w: Work):
    w.counters[LINKING] = 0


@wp.kernel
def link_hook(t: Members, g: PieceWork, w: Work):
    """Per particle: hook the roots of its clusters under the smallest of them; raise `LINKING`
    (another round) where a root was hooked elsewhere meanwhile (a concurrent hook: the union
    may be incomplete)."""
    i = wp.tid()
    if i >= t.active[PARTICLES]:
        return
    start = t.particle_offsets[i]
    end = t.particle_offsets[i + 1]
    if end - start < 2:
        return
    a = find_root(g.link, t.member_cluster[t.particle_members[start]])
    for j in range(start + 1, end):
        b = find_root(g.link, t.member_cluster[t.particle_members[j]])
        if a != b:
            lo = wp.min(a, b)
            hi = wp.max(a, b)
            if fetch_min(g.link, hi, lo) != hi:
                w.counters[LINKING] = 1
            a = lo


@wp.kernel
def link_compress(t: Members, g: PieceWork):
    c = wp.tid()
    if c >= t.active[CLUSTERS]:
        return
    g.link[c] = find_root(g.link, c)


@wp.kernel
def piece_sizes(t: Members, g: PieceWork):
    """Per particle of some cluster: one more particle for its piece (the root of its first
    cluster). (CUDA; the CPU runs `piece_sizes_by_chunk`.)"""
    i = wp.tid()
    if i >= t.active[PARTICLES] or t.particle_offsets[i + 1] == t.particle_offsets[i]:
        return
    wp.atomic_add(g.size, g.link[t.member_cluster[t.particle_members[t.particle_offsets[i]]]], 1)


#: Particles per row of `piece_sizes_by_chunk`.
PIECE_CHUNK = wp.constant(256)


@wp.kernel
def piece_sizes_by_chunk(t: Members, g: PieceWork):
    """`piece_sizes` on the CPU, split over the host threads: one row per chunk of
    `PIECE_CHUNK` particles, which counts each run of consecutive particles of one piece and
    adds it to the piece's size once (`atomics.fetch_add`: a few pieces take every particle,
    so one real atomic per particle would serialise the threads on them). Sums: the same sizes
    in any order."""
    chunk = wp.tid()
    n = t.active[PARTICLES]
    if chunk >= (n + PIECE_CHUNK - 1) // PIECE_CHUNK:
        return
    root = int(-1)
    run = int(0)
    for i in range(chunk * PIECE_CHUNK, wp.min(n, (chunk + 1) * PIECE_CHUNK)):
        if t.particle_offsets[i + 1] > t.particle_offsets[i]:
            r = g.link[t.member_cluster[t.particle_members[t.particle_offsets[i]]]]
            if r != root:
                if run > 0:
                    fetch_add(g.size, root, run)
                root = r
                run = 0
            run += 1
    if run > 0:
        fetch_add(g.size, root, run)


@wp.kernel
def piece_claims(t: Members, r: Rows, g: PieceWork):
    c = wp.tid()
    if c >= t.active[CLUSTERS] or g.link[c] != c:
        return
    wp.atomic_max(g.best_size, r.piece[c], g.size[c])


@wp.kernel
def piece_winners(t: Members, r: Rows, g: PieceWork):
    c = wp.tid()
    if c >= t.active[CLUSTERS] or g.link[c] != c:
        return
    if g.size[c] == g.best_size[r.piece[c]]:
        wp.atomic_min(g.best_root, r.piece[c], c)


@wp.kernel
def piece_fresh(t: Members, r: Rows, g: PieceWork, w: Work):
    """1 for a root that did not win its claim (it gets a fresh id); counts the pieces."""
    c = wp.tid()
    if c >= t.active[CLUSTERS] or g.link[c] != c:
        return
    wp.atomic_add(w.counters, PIECES, 1)
    if g.best_root[r.piece[c]] != c:
        g.fresh[c] = 1


@wp.kernel
def piece_ids(t: Members, r: Rows, g: PieceWork, w: Work, piece_fragment: wp.array(dtype=int)):
    """The id of every root: its claim or a fresh one (`NEXT_FRAGMENT` + rank); into `table`."""
    c = wp.tid()
    if c >= t.active[CLUSTERS] or g.link[c] != c:
        return
    if g.fresh[c] != 0:
        g.table[c] = w.counters[NEXT_FRAGMENT] + g.fresh_rank[c]
    else:
        g.table[c] = piece_fragment[r.piece[c]]


@wp.kernel
def piece_commit(t: Members, r: Rows, g: PieceWork, w: Work, fresh_total: wp.array(dtype=int), slot: int,
                 piece_fragment: wp.array(dtype=int)):
    """Adopt the new labelling: every cluster's root, the root -> id table, the counters."""
    c = wp.tid()
    if c >= wp.max(t.active[CLUSTERS], 1):
        return
    if c == 0:
        w.counters[NEXT_FRAGMENT] = w.counters[NEXT_FRAGMENT] + fresh_total[slot]
        w.counters[MULTI_PIECE] = 1 if w.counters[PIECES] > 1 else 0
    if c >= t.active[CLUSTERS]:
        return
    root = g.link[c]
    r.piece[c] = root
    if root == c:
        piece_fragment[c] = g.table[c]


@wp.kernel
def particle_fragments(t: Members, r: Rows, g: PieceWork):
    i = wp.tid()
    if i >= t.active[PARTICLES] or t.particle_offsets[i + 1] == t.particle_offsets[i]:
        return
    r.fragment[i] = g.table[g.link[t.member_cluster[t.particle_members[t.particle_offsets[i]]]]]
