"""The NumPy oracle of the fracture topology change (ALGORITHM.md §9, decisions 3, 6, 9).

The solver changes the topology on the device (`kernels/topology_change.py`); this module does
the same change on a host `Topology`, in float64 and plain NumPy, for the tests to check the
kernels against (`test/test_fracture_device.py`). Given the candidates (per cluster: largest
elastic principal stretch sigma_1 of F^e, its world-space direction, excess sigma_1 - 1 -
tau_c > 0), `apply_fracture` returns a new, derived `Topology` plus the maps needed to carry
per-particle and per-cluster state over to it.

Pipeline of `apply_fracture` (one call per fracturing step, "topology rebuilt once per step"):

1. `select_candidates`: decreasing excess, ties by cluster id; greedily keep a candidate
   unless it shares a particle with one already kept (those are deferred to the next step).
   Kept clusters are pairwise particle-disjoint, so their splits are independent of each
   other and the result does not depend on the processing order (only indices do).
2. Split each kept cluster c (§9.2) by the plane through its current world COM with the
   candidate normal; members on the positive side (>= 0) move to a new cluster c'.
3. Crack propagation by cloning (§9.3): a particle of c or c' whose other clusters have their
   COM on the opposite side of the plane gets one clone that takes all those memberships; the
   mass is split by weight (every effective mass mu_ic, hence every cluster mass and COM, is
   unchanged).
4. Outliers (§9.5), culling (§9.6) of the halves made by the splits, removal of particles in
   no cluster (§9.7), compaction in order, `derive(recentre=True)` (2016 semantics:
   q_ic = r_i - rbar_c).

Mass is conserved exactly (to rounding) except for the mass of removed particles, which is
reported as `TopologyChange.removed_mass` [kg].
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from csm_ros.solver.topology.topology import (Topology, cluster_aqq, column_norms, member_columns, pseudo_inverse_sym, segment_sums,
                       stable_argsort, weighted_means)

#: A cluster whose mass is below this fraction of the total mass is culled. The reference
#: uses an absolute 1e-4 kg, which depends on the scene's scale (ALGORITHM.md §9.6); a
#: relative test keeps the same intent (cull numerically massless clusters) at any scale.
RELATIVE_MIN_CLUSTER_MASS = 1e-9

#: Clusters whose A_qq has a rank below this are culled (decision 6: rank < 2).
MIN_CLUSTER_RANK = 2


@dataclass
class Candidate:
    """A cluster the device found over its toughness.

    Attributes:
        cluster: cluster index in the current topology.
        normal: float64 [3] world-space unit direction of largest elastic stretch (U[:, 0]).
        stretch: largest elastic principal stretch sigma_1 [1].
        excess: sigma_1 - 1 - tau_c [1] (> 0); the priority.
    """

    cluster: int
    normal: np.ndarray
    stretch: float
    excess: float


@dataclass
class FractureEvent:
    """One performed split, with indices of the new topology.

    Attributes:
        cluster: new index of the half that kept the cluster's slot (c), -1 if it was culled.
        new_cluster: new index of the appended half (c'), -1 if it was culled.
        location: float64 [3] world COM of the cluster before the split (a point of the
            crack plane) [m].
        normal: float64 [3] unit crack-plane normal (world).
        stretch: sigma_1 of the candidate [1].
    """

    cluster: int
    new_cluster: int
    location: np.ndarray
    normal: np.ndarray
    stretch: float
    step: int = 0        # step in which it happened (set by the solver)
    time: float = 0.0    # simulated time at the end of that step [s] (set by the solver)


@dataclass
class TopologyChange:
    """Result of `apply_fracture`.

    Attributes:
        topology: the new, derived topology (N' particles, C' clusters).
        particle_source: int64 [N'] old particle index each new particle copies its state
            (position, velocity, ...) from; clones point at their (old) parent.
        cluster_source: int64 [C'] old cluster index each new cluster copies its state
            (F^p, toughness, ...) from; both halves of a split point at the split cluster.
        split_clusters: int64 [S, 2] (new index of c, new index of c') for each performed
            split, -1 for a half that was culled afterwards.
        fractured_clusters: int64 [F] sorted new indices of all surviving halves (the
            clusters whose just_fractured flag / toughness clock the caller resets).
        events: one `FractureEvent` per performed split (in selection order).
        deferred: old cluster indices of candidates not split this step because of a
            particle conflict or because capacity ran out (selection order); re-test them
            next step.
        skipped: old cluster indices of kept candidates that were not split because one
            side of the plane was empty or the normal was not a finite nonzero vector.
        removed_mass: total mass of the removed particles [kg]; sum(m_before) ==
            sum(m_after) + removed_mass to rounding.
        removed_particles: number of particles removed because they were left in no cluster.
        culled_clusters: number of clusters deleted by culling.
        outlier_clones: number of particles cloned by the outlier pass.
        capacity_exhausted: True if a capacity limit stopped splitting or outlier cloning.
    """

    topology: Topology
    particle_source: np.ndarray
    cluster_source: np.ndarray
    split_clusters: np.ndarray
    fractured_clusters: np.ndarray
    events: list[FractureEvent] = field(default_factory=list)
    deferred: list[int] = field(default_factory=list)
    skipped: list[int] = field(default_factory=list)
    removed_mass: float = 0.0
    removed_particles: int = 0
    culled_clusters: int = 0
    outlier_clones: int = 0
    capacity_exhausted: bool = False


# ----------------------------------------------------------------------------- selection


def _priority_key(c: Candidate):
    excess = float(c.excess)
    if not math.isfinite(excess):
        excess = -math.inf  # NaN / -inf last; +inf is clamped to a very large priority
    if excess == math.inf:
        excess = 1e300
    n = np.asarray(c.normal, np.float64).reshape(-1)
    # Full key (not only excess and id) so duplicates of one cluster are ordered
    # independently of the input order too.
    return (-excess, int(c.cluster), -float(c.stretch), tuple(float(v) for v in n))


def select_candidates(topo: Topology, candidates) -> tuple[list[Candidate], list[int]]:
    """Conflict-free selection of the clusters to split this step (decision 9).

    Candidates are sorted by decreasing `excess`, ties by cluster id; each is kept unless it
    shares a particle with an already kept one (then it is deferred). Repeated entries of a
    cluster after its first are dropped. The result does not depend on the input order.

    Returns (chosen candidates in selection order, deferred old cluster indices in order).
    Raises ValueError for a cluster index outside [0, C).
    """
    C = topo.cluster_count
    ordered = sorted(candidates, key=_priority_key)
    claimed = np.zeros(topo.particle_count, dtype=bool)
    seen: set[int] = set()
    chosen: list[Candidate] = []
    deferred: list[int] = []
    for cand in ordered:
        c = int(cand.cluster)
        if c < 0 or c >= C:
            raise ValueError(f"fracture candidate cluster {c} outside [0, {C})")
        if c in seen:
            continue
        seen.add(c)
        members = topo.cluster_members(c)
        if claimed[members].any():
            deferred.append(c)
            continue
        claimed[members] = True
        chosen.append(cand)
    return chosen, deferred


# ----------------------------------------------------------------------------- editing


class _Editor:
    """Mutable working state of one fracture pass (pre-compaction indices).

    Memberships are never created or deleted before culling: a split re-labels the cluster
    of some memberships (c -> c'), cloning re-points the particle of some memberships
    (i -> i'). A clone's memberships are a subset of its root (original) particle's, so the
    input's particle -> membership CSR, filtered by the current `mem_particle`, lists the
    memberships of any particle.
    """

    def __init__(self, topo: Topology, x: np.ndarray, extra_particles: int, extra_clusters: int):
        self.topo = topo
        self.x = x
        N, C = topo.particle_count, topo.cluster_count
        self.n_particles, self.n_clusters = N, C
        self.mem_cluster = topo.member_cluster.astype(np.int64, copy=True)
        self.mem_particle = topo.member_particle.astype(np.int64, copy=True)
        self.mem_weight = np.asarray(topo.member_weight, np.float64)
        self.mem_mu = np.asarray(topo.member_mass, np.float64)
        self.p_off = topo.particle_offsets
        self.p_mem = topo.particle_members
        self.masses = np.empty(N + extra_particles)
        self.masses[:N] = topo.masses
        self.root = np.empty(N + extra_particles, np.int64)
        self.root[:N] = np.arange(N)
        self.clone_parent = np.empty(extra_particles, np.int64)  # parent of each crack clone
        self.com = np.zeros((C + extra_clusters, 3))
        # the members' positions as columns [3, K]; they stay valid through the edits, since a
        # clone sits at its root particle's position
        self.member_x = member_columns(x, self.mem_particle)
        self.com[:C] = weighted_means(self.member_x, self.mem_mu, topo.cluster_offsets, topo.cluster_mass)
        self.cluster_parent = np.empty(C + extra_clusters, np.int64)
        self.cluster_parent[:C] = np.arange(C)
        self.cluster_mems: dict[int, np.ndarray] = {}

    def memberships_of_cluster(self, c: int) -> np.ndarray:
        got = self.cluster_mems.get(c)
        if got is None:
            got = np.arange(self.topo.cluster_offsets[c], self.topo.cluster_offsets[c + 1], dtype=np.int64)
        return got

    def memberships_of_particles(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """All current memberships of particles P (int64 [n]): (owner position in P, membership)."""
        roots = self.root[P]
        starts = self.p_off[roots]
        lens = self.p_off[roots + 1] - starts
        owner = np.repeat(np.arange(len(P), dtype=np.int64), lens)
        seg_begin = np.repeat(np.cumsum(lens) - lens, lens)
        pos = np.arange(int(lens.sum()), dtype=np.int64) - seg_begin + np.repeat(starts, lens)
        m = self.p_mem[pos]
        keep = self.mem_particle[m] == P[owner]
        return owner[keep], m[keep]

    def positions(self, particles: np.ndarray) -> np.ndarray:
        return self.x[self.root[particles]]

    def com_of(self, mems: np.ndarray) -> np.ndarray:
        mu = self.mem_mu[mems]
        return (mu[:, None] * self.positions(self.mem_particle[mems])).sum(axis=0) / mu.sum()

    def split(self, cand: Candidate, particle_capacity, cluster_capacity):
        """Split one cluster. Returns ("ok", xbar, n), ("skip", None, None) or ("capacity", ...)."""
        c = int(cand.cluster)
        n = np.asarray(cand.normal, np.float64).reshape(3)
        norm = float(np.linalg.norm(n))
        if not math.isfinite(norm) or norm <= 0.0:
            return "skip", None, None
        n = n / norm
        mems = self.memberships_of_cluster(c)
        if len(mems) < 2:
            return "skip", None, None
        P = self.mem_particle[mems]
        xbar = self.com[c].copy()
        side = ((self.positions(P) - xbar) @ n) >= 0.0
        if side.all() or not side.any():
            return "skip", None, None

        owner, m = self.memberships_of_particles(P)
        W = np.bincount(owner, weights=self.mem_weight[m], minlength=len(P))
        d = self.mem_cluster[m]
        other = d != c  # c' does not exist yet; chosen clusters are particle-disjoint
        owner_o, m_o, d_o = owner[other], m[other], d[other]
        side_d = ((self.com[d_o] - xbar) @ n) >= 0.0
        opp = side_d != side[owner_o]
        owner_x, m_x = owner_o[opp], m_o[opp]
        n_opp = np.bincount(owner_x, minlength=len(P))
        clone_of = np.flatnonzero(n_opp > 0)
        n_clones = len(clone_of)
        if cluster_capacity is not None and self.n_clusters + 1 > cluster_capacity:
            return "capacity", None, None
        if particle_capacity is not None and self.n_particles + n_clones > particle_capacity:
            return "capacity", None, None

        # -- commit: the split (§9.2)
        c_new = self.n_clusters
        self.n_clusters += 1
        self.cluster_parent[c_new] = c
        stay, move = mems[~side], mems[side]
        self.mem_cluster[move] = c_new
        self.cluster_mems[c] = stay
        self.cluster_mems[c_new] = move
        # -- crack propagation (§9.3): one clone per particle with opposite-side clusters
        if n_clones:
            clone_ids = self.n_particles + np.arange(n_clones, dtype=np.int64)
            self.n_particles += n_clones
            clone_at = np.full(len(P), -1, np.int64)
            clone_at[clone_of] = clone_ids
            self.mem_particle[m_x] = clone_at[owner_x]
            W_opp = np.bincount(owner_x, weights=self.mem_weight[m_x], minlength=len(P))
            parents = P[clone_of]
            m_clone = (W_opp[clone_of] / W[clone_of]) * self.masses[parents]
            self.masses[parents] -= m_clone
            self.masses[clone_ids] = m_clone
            self.root[clone_ids] = self.root[parents]
            self.clone_parent[clone_ids - self.topo.particle_count] = parents
        self.com[c] = self.com_of(stay)
        self.com[c_new] = self.com_of(move)
        return "ok", xbar, n


def apply_fracture(
    topo: Topology,
    x: np.ndarray,
    candidates,
    *,
    outlier_threshold: float,
    max_stretch: float,
    min_cluster_size: int,
    particle_capacity: int | None = None,
    cluster_capacity: int | None = None,
    reference_mass: float | None = None,
) -> TopologyChange:
    """Perform the fracture topology changes of one step and return the new topology.

    Args:
        topo: current derived topology (N particles, C clusters, K memberships).
        x: float [N, 3] current world positions [m].
        candidates: iterable of `Candidate` (old cluster indices); may be empty, in which
            case only outliers, culling and lonely-particle removal run.
        outlier_threshold: theta_o [1]; a member i of c with n_i > 1 and
            |x_i - xbar_c| > (1 + max_stretch) theta_o |q_ic| is split off into a clone that
            belongs only to c. A non-positive or infinite value disables the outlier pass.
        max_stretch: strain limit gamma [1], one value or one per body (indexed by
            `topo.particle_body`).
        min_cluster_size: halves of a split with fewer members are culled [1].
        particle_capacity, cluster_capacity: optional maximum particle / cluster rows at any
            point of the pass (before compaction, so the result never exceeds them). A split
            that would exceed one is not performed: it and all later chosen candidates are
            deferred, outlier cloning is truncated, and `capacity_exhausted` is set. Never raises
            for capacity.

        reference_mass: the mass [kg] the relative culling threshold scales (default: the
            current total).

    Indices follow the device (`kernels/topology_change.py`): new halves in the order of the
    split clusters' ids, then particles in the order originals, crack clones (by parent),
    outlier clones (by parent, then the parent's membership order), compacted in that order.

    Returns a `TopologyChange` whose topology is derived with `recentre=True`.
    """
    x = np.asarray(x, np.float64).reshape(topo.particle_count, 3)
    candidates = list(candidates)
    chosen, deferred = select_candidates(topo, candidates)
    chosen = sorted(chosen, key=lambda cand: int(cand.cluster))  # halves appended in cluster-id order
    order_rank: dict[int, int] = {}
    for k, c in enumerate(sorted(candidates, key=_priority_key)):
        order_rank.setdefault(int(c.cluster), k)
    extra_p = int(sum(len(topo.cluster_members(int(c.cluster))) for c in chosen))
    ed = _Editor(topo, x, extra_p, len(chosen))
    capacity_exhausted = False
    skipped: list[int] = []
    performed: list[tuple[int, int, np.ndarray, np.ndarray, float]] = []
    for k, cand in enumerate(chosen):
        status, xbar, n = ed.split(cand, particle_capacity, cluster_capacity)
        if status == "capacity":
            capacity_exhausted = True
            deferred.extend(int(c.cluster) for c in chosen[k:])
            break
        if status == "skip":
            skipped.append(int(cand.cluster))
            continue
        performed.append((int(cand.cluster), ed.n_clusters - 1, xbar, n, float(cand.stretch)))
    deferred.sort(key=lambda c: order_rank[c])
    N0 = topo.particle_count
    # the device's particle order: originals, crack clones by parent, outlier clones by parent
    # and then the parent's membership order (position in the root's particle CSR)
    crack_parent = ed.clone_parent[:ed.n_particles - N0].copy()
    order_key = np.concatenate([np.arange(N0), N0 + np.argsort(np.argsort(crack_parent, kind="stable"),
                                                                 kind="stable")]).astype(np.int64)

    Np, C = ed.n_particles, ed.n_clusters
    masses = ed.masses[:Np].copy()
    root = ed.root[:Np].copy()
    com = ed.com[:C]
    mc, mp, w, mu = ed.mem_cluster, ed.mem_particle, ed.mem_weight, ed.mem_mu
    rest = np.asarray(topo.rest_positions, np.float64)

    # Rest offsets and A_qq ranks change only for the split halves (their member sets
    # changed; cloning and outlier splitting keep every mu_ic and r_i): recompute those,
    # keep the input's for every other cluster.
    C0 = topo.cluster_count
    touched = np.zeros(C, bool)
    touched[C0:] = True
    touched[ed.cluster_parent[C0:C]] = True
    t_cl = np.flatnonzero(touched)
    t_mem = np.flatnonzero(touched[mc])
    local = np.searchsorted(t_cl, mc[t_mem])
    order = stable_argsort(local, len(t_cl))  # the touched memberships cluster by cluster (CSR)
    t_mem, local = t_mem[order], local[order]
    t_off = np.concatenate([[0], np.cumsum(np.bincount(local, minlength=len(t_cl)))])
    mu_t = mu[t_mem]
    M_t = segment_sums(mu_t, t_off)
    r_t = member_columns(rest, root[mp[t_mem]])
    q_t = r_t - weighted_means(r_t, mu_t, t_off, M_t).T.take(local, axis=1)
    q = np.array(topo.member_rest_offset, np.float64, copy=True).reshape(-1, 3)
    q[t_mem] = q_t.T
    rank = np.concatenate([np.asarray(topo.cluster_rank, np.int64), np.zeros(C - C0, np.int64)])
    rank[t_cl] = pseudo_inverse_sym(cluster_aqq(mu_t, q_t, t_off), M_t)[1]

    # -- outliers (§9.5), vectorised over all memberships
    outlier_clones = 0
    if outlier_threshold > 0.0 and math.isfinite(outlier_threshold) and len(mp):
        dist = column_norms(ed.member_x - member_columns(com, mc))  # (x of root[mp], unchanged by the splits)
        n_i = np.bincount(mp, minlength=Np)
        gamma = np.broadcast_to(np.asarray(max_stretch, np.float64), (1,)) if np.ndim(max_stretch) == 0 else \
            np.asarray(max_stretch, np.float64)
        body = np.asarray(topo.particle_body, np.int64)[root[mp]]
        gamma_m = gamma[0] if np.ndim(max_stretch) == 0 else gamma[body]
        # (a cluster of one member has none: distance and offset are both round-off there)
        size = np.bincount(mc, minlength=C)
        out = (n_i[mp] > 1) & (size[mc] > 1) & (dist > (1.0 + gamma_m) * outlier_threshold * column_norms(q.T))
        if out.any():
            # A particle whose memberships are all outliers keeps the one of its highest
            # cluster (the reference visits clusters in order and stops at n_i == 1).
            n_out = np.bincount(mp[out], minlength=Np)
            full = out & (n_out[mp] == n_i[mp])
            if full.any():
                idx = np.flatnonzero(full)
                o = idx[np.lexsort((mc[idx], mp[idx]))]
                last = np.r_[mp[o][1:] != mp[o][:-1], True]
                out[o[last]] = False
            idx = np.flatnonzero(out)
            if particle_capacity is not None and Np + len(idx) > particle_capacity:
                capacity_exhausted = True
                idx = idx[:max(0, particle_capacity - Np)]
            if len(idx):
                csr_pos = np.empty(len(ed.p_mem), np.int64)
                csr_pos[ed.p_mem] = np.arange(len(ed.p_mem))
                idx = idx[np.lexsort((csr_pos[idx], order_key[mp[idx]]))]
                W = np.bincount(mp, weights=w, minlength=Np)
                parents = mp[idx]
                m_clone = (w[idx] / W[parents]) * masses[parents]
                np.subtract.at(masses, parents, m_clone)
                masses = np.concatenate([masses, m_clone])
                root = np.concatenate([root, root[parents]])
                mp = mp.copy()
                mp[idx] = Np + np.arange(len(idx), dtype=np.int64)
                order_key = np.concatenate([order_key, Np + np.arange(len(idx), dtype=np.int64)])
                Np += len(idx)
                outlier_clones = len(idx)

    # -- culling (§9.6): size, rank of A_qq, relative mass
    W = np.bincount(mp, weights=w, minlength=Np)
    mu = (w / np.where(W[mp] > 0, W[mp], 1.0)) * masses[mp]
    counts = np.bincount(mc, minlength=C)
    M = np.bincount(mc, weights=mu, minlength=C)
    total_mass = float(masses.sum()) if reference_mass is None else float(reference_mass)
    # only the halves of this pass's splits can have changed: the other clusters stay as accepted
    cull = touched & ((counts < min_cluster_size) | (rank < MIN_CLUSTER_RANK) |
                      (M <= RELATIVE_MIN_CLUSTER_MASS * total_mass))
    keep_mem = ~cull[mc]

    # -- lonely particles (§9.7)
    alive = np.bincount(mp[keep_mem], minlength=Np) > 0
    removed_mass = float(masses[~alive].sum())

    # -- compaction (in the device's order)
    perm = np.argsort(order_key, kind="stable")
    masses, root, alive = masses[perm], root[perm], alive[perm]
    rank_of = np.empty(Np, np.int64)
    rank_of[perm] = np.arange(Np)
    mp = rank_of[mp]
    new_p = np.cumsum(alive) - 1
    new_c = np.cumsum(~cull) - 1
    new_c[cull] = -1
    kept_mems = np.flatnonzero(keep_mem)
    kept_mems = kept_mems[stable_argsort(new_c[mc[kept_mems]], C)]
    C_new = int((~cull).sum())
    offsets = np.zeros(C_new + 1, np.int64)
    offsets[1:] = np.cumsum(np.bincount(new_c[mc[kept_mems]], minlength=C_new))
    particle_source = root[alive].astype(np.int64)
    new_topo = Topology(
        rest_positions=rest[particle_source].copy(),
        masses=masses[alive].copy(),
        particle_body=np.asarray(topo.particle_body)[particle_source].copy(),
        cluster_offsets=offsets,
        member_particle=new_p[mp[kept_mems]].astype(np.int64),
        member_weight=w[kept_mems].copy(),
    ).derive(recentre=True)

    events, pairs = [], []
    for c_old, c_half, xbar, n, stretch in performed:
        a, b = int(new_c[c_old]), int(new_c[c_half])
        pairs.append((a, b))
        events.append(FractureEvent(cluster=a, new_cluster=b, location=xbar, normal=n, stretch=stretch))
    split_clusters = np.asarray(pairs, np.int64).reshape(-1, 2)
    fractured = np.unique(split_clusters[split_clusters >= 0]).astype(np.int64)
    return TopologyChange(
        topology=new_topo,
        particle_source=particle_source,
        cluster_source=ed.cluster_parent[:C][~cull].astype(np.int64),
        split_clusters=split_clusters,
        fractured_clusters=fractured,
        events=events,
        deferred=deferred,
        skipped=skipped,
        removed_mass=removed_mass,
        removed_particles=int((~alive).sum()),
        culled_clusters=int(cull.sum()),
        outlier_clones=outlier_clones,
        capacity_exhausted=capacity_exhausted,
    )


# ----------------------------------------------------------------------------- invariants


def check_topology(topo: Topology, *, min_cluster_size: int = 1, check_derived: bool = True) -> list[str]:
    """Return a list of violated invariants (empty when the topology is consistent).

    Checks shapes, index ranges, no empty (or smaller than `min_cluster_size`) cluster, no
    particle in no cluster, no repeated (cluster, particle) membership, positive finite
    masses and weights, and (with `check_derived`) that the derived arrays match the primary
    ones: both CSR directions, W_i, shares summing to 1, cluster masses summing to the total.
    """
    errs: list[str] = []
    N, C, K = topo.particle_count, topo.cluster_count, topo.membership_count
    off = np.asarray(topo.cluster_offsets)
    if np.asarray(topo.rest_positions).shape != (N, 3):
        errs.append(f"rest_positions shape {np.asarray(topo.rest_positions).shape} != ({N}, 3)")
    if len(topo.particle_body) != N:
        errs.append("particle_body length != N")
    if len(topo.member_weight) != K:
        errs.append("member_weight length != K")
    if len(off) < 1 or off[0] != 0 or off[-1] != K or np.any(np.diff(off) < 0):
        errs.append("cluster_offsets not a CSR offset array of the memberships")
        return errs
    mp = np.asarray(topo.member_particle)
    if K and (mp.min() < 0 or mp.max() >= N):
        errs.append("member_particle out of range")
        return errs
    counts = np.diff(off)
    if np.any(counts == 0):
        errs.append(f"empty clusters: {np.flatnonzero(counts == 0)[:10].tolist()}")
    small = np.flatnonzero(counts < min_cluster_size)
    if min_cluster_size > 1 and len(small):
        errs.append(f"clusters below {min_cluster_size} members: {small[:10].tolist()}")
    pcount = np.bincount(mp, minlength=N)
    if np.any(pcount == 0):
        errs.append(f"particles in no cluster: {np.flatnonzero(pcount == 0)[:10].tolist()}")
    mc = np.repeat(np.arange(C, dtype=np.int64), counts)
    if K:
        key = mc * max(N, 1) + mp
        if len(np.unique(key)) != K:
            errs.append("repeated (cluster, particle) membership")
    m = np.asarray(topo.masses)
    if not np.all(np.isfinite(m)) or np.any(m <= 0):
        errs.append("non-positive or non-finite particle mass")
    wt = np.asarray(topo.member_weight)
    if not np.all(np.isfinite(wt)) or np.any(wt <= 0):
        errs.append("non-positive or non-finite membership weight")
    if not check_derived or errs:
        return errs
    if not np.array_equal(topo.member_cluster, mc):
        errs.append("member_cluster inconsistent with cluster_offsets")
    poff = np.asarray(topo.particle_offsets)
    if len(poff) != N + 1 or not np.array_equal(np.diff(poff), pcount) or (len(poff) and poff[0] != 0):
        errs.append("particle_offsets inconsistent with member_particle")
        return errs
    pm = np.asarray(topo.particle_members)
    if len(pm) != K or not np.array_equal(np.sort(pm), np.arange(K)):
        errs.append("particle_members is not a permutation of the memberships")
        return errs
    owner = np.repeat(np.arange(N, dtype=np.int64), pcount)
    if not np.array_equal(mp[pm], owner):
        errs.append("particle_members not grouped by particle")
    same = owner[1:] == owner[:-1]
    if np.any(mc[pm][1:][same] <= mc[pm][:-1][same]):
        errs.append("particle_members not in ascending cluster order within a particle")
    W = np.bincount(mp, weights=wt, minlength=N)
    if not np.allclose(topo.particle_total_weight, W, rtol=1e-12, atol=0):
        errs.append("particle_total_weight inconsistent")
    share_sum = np.bincount(mp, weights=topo.member_share, minlength=N)
    if not np.allclose(share_sum, 1.0, rtol=0, atol=1e-12):
        errs.append("member shares do not sum to 1 per particle")
    total = float(m.sum())
    if abs(float(np.sum(topo.cluster_mass)) - total) > 1e-12 * max(total, 1e-300):
        errs.append("cluster masses do not sum to the total particle mass")
    return errs
