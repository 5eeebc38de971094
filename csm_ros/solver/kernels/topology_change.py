"""The fracture topology change on the device (ALGORITHM.md §9 with decisions 3, 6 and 9).

Every kernel here runs inside the captured step; `fracture.FractureStage` launches them in
this order and skips the phases a step does not need with device conditionals:

1. every step: `fracture_begin` (per-step counters), `cluster_centres` (detection,
   `kernels/fracture.py`; current centres of mass; the outlier distance test);
2. with candidates: the conflict-free selection (`select_best` / `select_decide` rounds over
   the undecided candidates until none is left: exactly the greedy pick in decreasing excess,
   ties by cluster id, of clusters that share no particle), `split_clusters` (the plane through
   the centre of mass, new halves appended in cluster-id order, their rest data and ranks),
   crack propagation by cloning over the split clusters' particles (`clone_count`,
   `clone_apply`: one clone per particle whose other clusters lie on the far side, clones
   appended in parent order);
3. where the outlier test (in `cluster_centres`, and in `split_clusters` for the halves)
   found one: `outlier_mark`;
4. when anything changed: culling of split halves (`cull_check`), the outlier clones and the
   particles left in no cluster (`particle_keep`), compaction in order into staged `Members` /
   `Rows` arrays (`scatter_clusters`, `scatter_members`, `gather_particles`), the fracture
   events (`write_events`), `commit_*` back into the live arrays, `rederive_clusters` (the
   memberships back, their shares; rest offsets, A_qq pseudo-inverse, rank, width, rest sums
   of the clusters whose memberships changed), fragment labels and ids (`kernels/pieces.py`).

On the CPU every pass covers the live rows only (the guard each kernel starts with,
`host_threads.launch`), the rows a pass appended after them (``t.active[...]`` plus
`CHOSEN` halves, `CLONES` / `OUTLIERS` clones) or the clusters and particles the change
touches (the candidates, the split clusters' members); the scans stop at the same counts
(`FractureStage._live_rows`), so a pass leaves the rows past its bound as they were and no
reader looks there. A particle or cluster the change left alone skips the work that would
reproduce what it has (`particle_keep`'s fast path, `TopologyArrays.cluster_derived`).

Memberships are never created: a split relabels the cluster of the moved ones (c -> c'), a
clone relabels the particle (i -> i'), culling drops whole clusters. Particle masses are the
sums of their memberships' effective masses mu_ic, so cloning conserves mass exactly and
culling re-normalises the surviving memberships of a particle. Integer counters only (atomic
adds of ints, scans): the same choices on CPU and CUDA.
"""

import warp as wp

from csm_ros.solver.topology.topology import PINV_ABSOLUTE_SPREAD, PINV_RELATIVE_TOL
from .active import CLUSTERS, MEMBERS, PARTICLES
from .fracture import cluster_toughness, excess_over_toughness, stretch_deviation
from .linalg import jacobi_right_vectors, safe_inverse, signed_svd
from .material_row import MAX_STRETCH, TOUGHNESS, MaterialRow
from .profile import REFERENCE_2016
from .reference_collision import ProxyPlanes, add_proxy_plane
from .step_row import DELAY_REPEATED, STEP_DT, StepRow
from .reductions import block_max, block_sum
from .shape_matching import centred_frame

# -- counters (int [COUNTER_SLOTS]) ------------------------------------------------------------
#: candidates found by detection this step
CANDIDATES = wp.constant(0)
#: candidates still undecided in the current selection round
UNDECIDED = wp.constant(1)
#: chosen clusters, and the sum of their member counts (bound on the clones of the split)
CHOSEN = wp.constant(2)
CLONE_BOUND = wp.constant(3)
#: 1 when the chosen clusters fit the buffers and are split this step
GO = wp.constant(4)
#: performed splits, split clones and outlier clones of this step
SPLITS = wp.constant(5)
CLONES = wp.constant(6)
OUTLIERS = wp.constant(7)
#: anything to rebuild: splits + outlier clones + culled clusters + particles in no cluster
CHANGED = wp.constant(8)
#: live counts after the change
KEPT_CLUSTERS = wp.constant(9)
KEPT_MEMBERS = wp.constant(10)
KEPT_PARTICLES = wp.constant(11)
#: rows a step would have needed when it did not fit (0: it fitted)
NEED_PARTICLES = wp.constant(12)
NEED_CLUSTERS = wp.constant(13)
#: culled clusters and removed particles of this step
CULLED = wp.constant(14)
REMOVED = wp.constant(15)
#: connected-components loop flag
LINKING = wp.constant(16)
#: persistent: events written so far, next unused fragment id, steps taken, live pieces
EVENT_HEAD = wp.constant(17)
NEXT_FRAGMENT = wp.constant(18)
STEP = wp.constant(19)
PIECES = wp.constant(20)
#: 1 when there is more than one piece (collisions look for contacts)
MULTI_PIECE = wp.constant(21)
#: the round of the step's topology change (profile reference_2016: candidates deferred by a
#: conflicting split of the same step are split in further rounds)
ROUND = wp.constant(22)
#: persistent: 1 asks the next step to rebuild (particles in no cluster at upload)
REBUILD_REQUESTED = wp.constant(23)
#: memberships beyond their outlier distance this step (the cluster pass's test)
OUTLIER_HINT = wp.constant(24)
#: persistent: the live counts (a copy of `active`, so one copy brings the host everything)
LIVE_PARTICLES = wp.constant(25)
LIVE_CLUSTERS = wp.constant(26)
LIVE_MEMBERS = wp.constant(27)
#: candidates of this round deferred to the next (profile reference_2016)
DEFERRED = wp.constant(28)
#: 1 when an earlier round of this step changed the topology
STEP_CHANGED = wp.constant(29)
#: persistent: split half-spaces not added to a full self-collision proxy (profile reference_2016)
PLANES_DROPPED = wp.constant(30)
#: the rows the scan of `outlier_count` covers: the particles before the outlier clones when
#: `outlier_mark` found a membership to split off, else 0 (nothing to scan)
OUTLIER_ROWS = wp.constant(31)
COUNTER_SLOTS = 32
#: the per-step slots `fracture_begin` clears
PER_STEP_SLOTS = 17

#: Cluster selection status.
NOT_CANDIDATE = wp.constant(0)
UNDECIDED_CANDIDATE = wp.constant(1)
CHOSEN_CANDIDATE = wp.constant(2)
REJECTED_CANDIDATE = wp.constant(3)

#: Pseudo-inverse thresholds: those of the host derivation (topology.py), the spread squared.
PINV_RELATIVE = wp.constant(wp.float64(PINV_RELATIVE_TOL))
PINV_SPREAD2 = wp.constant(wp.float64(PINV_ABSOLUTE_SPREAD ** 2))


@wp.struct
class Members:
    """The live particle-cluster topology (the arrays of `TopologyArrays`, owned by the `State`)."""

    active: wp.array(dtype=int)
    cluster_offsets: wp.array(dtype=int)
    member_particle: wp.array(dtype=int)
    member_cluster: wp.array(dtype=int)
    member_mass: wp.array(dtype=float)
    member_share: wp.array(dtype=float)
    member_rest_offset: wp.array(dtype=wp.vec3)
    particle_offsets: wp.array(dtype=int)
    particle_members: wp.array(dtype=int)
    particle_mass: wp.array(dtype=float)
    rest_positions: wp.array(dtype=wp.vec3)
    particle_radius: wp.array(dtype=float)
    particle_body: wp.array(dtype=int)
    cluster_body: wp.array(dtype=int)
    cluster_mass: wp.array(dtype=float)
    cluster_mass64: wp.array(dtype=wp.float64)
    cluster_mq: wp.array(dtype=wp.vec3d)
    cluster_aqq_inv: wp.array(dtype=wp.mat33)
    cluster_width: wp.array(dtype=float)
    cluster_rank: wp.array(dtype=int)
    cluster_derived: wp.array(dtype=int)


@wp.struct
class Rows:
    """Per-particle and per-cluster dynamic rows (the arrays of `State`) that travel with a
    particle or cluster through cloning and compaction."""

    q: wp.array(dtype=wp.vec3)
    qd: wp.array(dtype=wp.vec3)
    flags: wp.array(dtype=int)
    fragment: wp.array(dtype=int)
    fp: wp.array(dtype=wp.mat33)
    hardening: wp.array(dtype=float)
    toughness_scale: wp.array(dtype=float)
    clock: wp.array(dtype=float)
    just_fractured: wp.array(dtype=int)
    piece: wp.array(dtype=int)
    pending: wp.array(dtype=float)
    # the step's uncommitted plastic state (the solver's matching-pass output: reference_2016
    # commits it after its fracture stage)
    fp_new: wp.array(dtype=wp.mat33)
    hardening_new: wp.array(dtype=float)
    # the self-collision's lineage and proxies (`kernels/reference_collision.py`)
    lineage: wp.array(dtype=int)
    sibling: wp.array(dtype=int)
    proxy_centre: wp.array(dtype=wp.vec3)
    proxy_planes: wp.array(dtype=ProxyPlanes)
    proxy_plane_count: wp.array(dtype=int)


@wp.struct
class Work:
    """Scratch of one topology change (capacity-sized)."""

    counters: wp.array(dtype=int)
    # clusters
    excess: wp.array(dtype=float)
    status: wp.array(dtype=int)
    parent: wp.array(dtype=int)
    partner: wp.array(dtype=int)
    com: wp.array(dtype=wp.vec3d)
    touched: wp.array(dtype=int)
    new_count: wp.array(dtype=int)
    new_mass: wp.array(dtype=float)
    new_rank: wp.array(dtype=int)
    cluster_flag: wp.array(dtype=int)
    cluster_value: wp.array(dtype=int)
    cluster_scan: wp.array(dtype=int)
    cluster_scan2: wp.array(dtype=int)
    event_location: wp.array(dtype=wp.vec3)
    event_normal: wp.array(dtype=wp.vec3)
    plane_normal: wp.array(dtype=wp.vec3)
    event_stretch: wp.array(dtype=float)
    event_rank: wp.array(dtype=int)
    performed: wp.array(dtype=int)
    cluster_dirty: wp.array(dtype=int)  # (compacted index: rest data to compute again)
    # particles
    best: wp.array(dtype=int)
    root: wp.array(dtype=int)
    particle_flag: wp.array(dtype=int)
    clone_flag: wp.array(dtype=int)  # (0 outside `clone_count` .. `clone_apply`)
    split_member: wp.array(dtype=int)  # (0 outside `clone_count` .. `particle_keep`)
    outlier_count: wp.array(dtype=int)  # (0 outside `outlier_mark` .. `particle_keep`)
    outlier_keep: wp.array(dtype=int)
    particle_fast: wp.array(dtype=int)
    particle_value: wp.array(dtype=int)
    particle_scan: wp.array(dtype=int)
    particle_scan2: wp.array(dtype=int)
    particle_scale: wp.array(dtype=float)
    # memberships
    member_rank: wp.array(dtype=int)
    member_flag: wp.array(dtype=int)
    member_outlier: wp.array(dtype=int)
    member_target: wp.array(dtype=int)


@wp.struct
class Event:
    """One performed split as the host reads it (indices after the change, -1: culled)."""

    cluster: int
    new_cluster: int
    location: wp.vec3
    normal: wp.vec3
    stretch: float
    step: int
    time: float


# -- helpers -----------------------------------------------------------------------------------
@wp.func
def root_of(p: int, t: Members, w: Work):
    """The particle whose (pre-change) particle CSR row lists the memberships of p."""
    if p < t.active[PARTICLES]:
        return p
    return w.root[p]


@wp.func
def better(a: int, b: int, excess: wp.array(dtype=float), ascending: int):
    """Candidate a goes before b: larger excess (`ascending`: smaller, the reference's order),
    ties by smaller cluster id."""
    ea = excess[a]
    eb = excess[b]
    if ascending != 0:
        ea = -ea
        eb = -eb
    return ea > eb or (ea == eb and a < b)


@wp.func
def block_exclusive_count(flag: int):
    """(number of lanes before this one with a nonzero flag, total over the block)."""
    t = wp.tile(flag)
    return wp.untile(wp.tile_scan_exclusive(t)), wp.tile_sum(t)[0]


@wp.func
def sym_rank_and_pinv(a: wp.mat33d, mass: wp.float64):
    """Rank and pseudo-inverse of a symmetric PSD 3x3 A_qq [kg m^2] (topology.pseudo_inverse_sym:
    eigenvalues below 1e-6 of the largest or below mass * 1e-12 m^2 count as zero)."""
    vec = wp.mat33d()
    val = wp.vec3d()
    wp.eig3(a, vec, val)
    top = wp.max(wp.max(wp.abs(val[0]), wp.abs(val[1])), wp.abs(val[2]))
    inv = wp.mat33d(wp.float64(0.0))
    rank = int(0)
    for k in range(3):
        lam = val[k]
        if top > wp.float64(0.0) and wp.abs(lam) > PINV_RELATIVE * top and wp.abs(lam) > mass * PINV_SPREAD2:
            rank += 1
            e = wp.vec3d(vec[0, k], vec[1, k], vec[2, k])
            inv += wp.outer(e, e) / lam
    return rank, inv


# -- 1. every step -----------------------------------------------------------------------------
@wp.kernel
def fracture_begin(counters: wp.array(dtype=int), per_step: int, active: wp.array(dtype=int)):
    """Clear the per-step counters, count the step, adopt a requested rebuild, copy the live
    counts (one thread)."""
    for i in range(per_step):
        counters[i] = 0
    counters[LIVE_PARTICLES] = active[PARTICLES]
    counters[LIVE_CLUSTERS] = active[CLUSTERS]
    counters[LIVE_MEMBERS] = active[MEMBERS]
    counters[OUTLIER_HINT] = 0
    counters[OUTLIER_ROWS] = 0
    counters[ROUND] = 0
    counters[DEFERRED] = 0
    counters[STEP_CHANGED] = 0
    counters[STEP] = counters[STEP] + 1
    counters[CHANGED] = counters[REBUILD_REQUESTED]
    counters[REBUILD_REQUESTED] = 0


@wp.func
def is_outlier(xp: wp.vec3d, com: wp.vec3d, q: wp.vec3, limit: float):
    """|x_i - xbar_c| > limit |q_ic| with limit = (1 + gamma) threshold (§9.5; 0 disables: the
    callers pass 0 for a cluster of one member, whose distance and offset are both round-off)."""
    return limit > 0.0 and wp.length(xp - com) > wp.float64(limit) * wp.float64(wp.length(q))


@wp.kernel
def cluster_centres(t: Members, r: Rows, x: wp.array(dtype=wp.vec3), fp: wp.array(dtype=wp.mat33),
                    material: wp.array(dtype=MaterialRow), threshold: float, stretch: wp.array(dtype=float),
                    step: wp.array(dtype=StepRow), exhausted: int, profile: int, w: Work,
                    stretch_dir: wp.array(dtype=wp.vec3)):
    """The fracture stage's cluster pass, one block per live cluster: detection
    (`kernels/fracture.py`: the excess of a candidate in `excess`, counted in `CANDIDATES`), the
    centre of mass from the current positions [m] (float64), the outlier distance test of the
    members (`member_outlier`, counted in `OUTLIER_HINT`), the per-step cluster scratch reset.
    Profile reference_2016: a candidate stays one only if its elastic deformation from the
    current positions still deviates by at least tau_c, and its `stretch_dir` becomes that
    deformation's largest right singular vector (the reference's S8 re-test); in a later round
    of the step (`ROUND` > 0) the candidates are those deferred (`Rows.pending`). `x` [m] and `fp`
    (F^p) are the positions and plastic deformations the stage tests (`FractureStage.record`);
    `step`: the step row (toughness boost, falloff, dt, delay; `kernels/step_row.py`)."""
    c, lane = wp.tid()
    if c >= t.active[CLUSTERS]:
        return
    retest = profile == REFERENCE_2016
    apq = wp.mat33(0.0)
    if retest:
        frame_com, apq, frame_rest_com = centred_frame(c, lane, t.cluster_offsets, t.member_particle, t.member_mass,
                                                       t.cluster_mass64, t.rest_positions, x)
    start = t.cluster_offsets[c]
    end = t.cluster_offsets[c + 1]
    s = wp.vec3d(0.0)
    m = start + lane
    while m < end:
        s += wp.float64(t.member_mass[m]) * wp.vec3d(x[t.member_particle[m]])
        m += wp.block_dim()
    s = block_sum(s)
    mass = t.cluster_mass64[c]
    com = s / mass if mass > wp.float64(0.0) else wp.vec3d(0.0)
    limit = float(0.0)
    if end - start > 1:  # (a single member is its cluster's centre: no outliers)
        limit = (1.0 + material[t.cluster_body[c]][MAX_STRETCH]) * threshold
    n_out = int(0)
    m = start + lane
    while m < end:
        flag = 0
        if is_outlier(wp.vec3d(x[t.member_particle[m]]), com, t.member_rest_offset[m], limit):
            flag = 1
            n_out += 1
        w.member_outlier[m] = flag
        m += wp.block_dim()
    n_out = block_sum(n_out)
    if lane == 0:
        if n_out > 0:
            wp.atomic_add(w.counters, OUTLIER_HINT, n_out)
        w.com[c] = com
        w.parent[c] = c
        w.partner[c] = -1
        w.touched[c] = 0
        w.status[c] = NOT_CANDIDATE
        w.plane_normal[c] = wp.vec3(0.0)
        excess = float(0.0)
        toughness = material[t.cluster_body[c]][TOUGHNESS]
        if w.counters[ROUND] == 0:
            excess = excess_over_toughness(c, stretch[c], toughness, r.toughness_scale[c], step[0], profile,
                                           exhausted, r.clock, r.just_fractured)
        else:  # a later round: the candidates a conflicting split deferred, nothing new
            excess = r.pending[c]
        r.pending[c] = 0.0
        if retest and excess > 0.0:
            a = apq @ t.cluster_aqq_inv[c]
            fe = a @ safe_inverse(fp[c])
            u, sigma, v = signed_svd(fe)
            tau = cluster_toughness(r.clock[c] - step[0][STEP_DT], toughness, r.toughness_scale[c], step[0],
                                    profile)
            if stretch_deviation(sigma[0], profile) < tau:
                excess = 0.0
            # V1 with the sign of the reference's SVD (which side keeps the cluster's index)
            v = jacobi_right_vectors(fe)
            v1 = wp.vec3(v[0, 0], v[1, 0], v[2, 0])
            stretch_dir[c] = v1
            plane = wp.vec3(0.0)
            if wp.abs(wp.determinant(a)) > 0.0:
                plane = wp.inverse(a) @ v1
                plane = plane / wp.length(plane) if wp.length(plane) > 0.0 else wp.vec3(0.0)
            w.plane_normal[c] = plane
        w.excess[c] = excess
        if excess > 0.0:
            w.status[c] = UNDECIDED_CANDIDATE
            wp.atomic_add(w.counters, CANDIDATES, 1)


# -- 2. selection ------------------------------------------------------------------------------
@wp.kernel
def selection_start(w: Work):
    w.counters[UNDECIDED] = 1


@wp.kernel
def select_best(t: Members, w: Work, ascending: int):
    """Per undecided candidate (one block), for each of its particles: the best candidate among
    the particle's clusters that is undecided or chosen (`better`). `select_decide` reads
    `best` only at these particles (a particle of two undecided candidates gets the same value
    from both)."""
    c, lane = wp.tid()
    if c >= t.active[CLUSTERS] or w.status[c] != UNDECIDED_CANDIDATE:
        return
    m = t.cluster_offsets[c] + lane
    while m < t.cluster_offsets[c + 1]:
        p = t.member_particle[m]
        best = int(-1)
        for j in range(t.particle_offsets[p], t.particle_offsets[p + 1]):
            d = t.member_cluster[t.particle_members[j]]
            s = w.status[d]
            if s == UNDECIDED_CANDIDATE or s == CHOSEN_CANDIDATE:
                if best < 0 or better(d, best, w.excess, ascending):
                    best = d
        w.best[p] = best
        m += wp.block_dim()


@wp.kernel
def select_decide(t: Members, w: Work, round_counter: wp.array(dtype=int), ascending: int):
    """Per undecided candidate (one block): chosen when it is the best at all its particles,
    rejected when one of its particles belongs to a chosen candidate, else undecided.
    `ascending` (profile reference_2016, which splits every candidate in turn): rejected, i.e.
    deferred to the next round, whenever it is not the best at all its particles, so that a
    split never goes before an earlier candidate it shares a particle with."""
    c, lane = wp.tid()
    if c >= t.active[CLUSTERS] or w.status[c] != UNDECIDED_CANDIDATE:
        return
    lose = int(0)
    wait = int(0)
    m = t.cluster_offsets[c] + lane
    while m < t.cluster_offsets[c + 1]:
        b = w.best[t.member_particle[m]]
        if b != c:
            wait = 1
            if w.status[b] == CHOSEN_CANDIDATE:
                lose = 1
        m += wp.block_dim()
    lose = block_sum(lose)
    wait = block_sum(wait)
    if lane == 0:
        if lose > 0:
            w.status[c] = REJECTED_CANDIDATE
        elif wait == 0:
            w.status[c] = CHOSEN_CANDIDATE
        elif ascending != 0:
            w.status[c] = REJECTED_CANDIDATE
        else:
            wp.atomic_add(round_counter, 0, 1)


@wp.kernel
def defer_rejected(t: Members, r: Rows, w: Work):
    """Profile reference_2016, per cluster (after `split_fits`): a candidate that lost to a
    conflicting chosen one is split in the next round of this step (the reference splits
    every candidate in turn): its excess goes to `Rows.pending`, counted in `DEFERRED`."""
    c = wp.tid()
    if c >= t.active[CLUSTERS] or w.counters[GO] == 0 or w.status[c] != REJECTED_CANDIDATE:
        return
    r.pending[c] = w.excess[c]
    wp.atomic_add(w.counters, DEFERRED, 1)


@wp.kernel
def next_round(counters: wp.array(dtype=int), per_round: int):
    """Start a further round of the step's topology change (one thread): the per-round slots
    cleared (what a round needed and did not fit is kept), what the earlier rounds changed kept
    in `STEP_CHANGED`."""
    if counters[CHANGED] != 0:
        counters[STEP_CHANGED] = 1
    need_p = counters[NEED_PARTICLES]
    need_c = counters[NEED_CLUSTERS]
    for i in range(per_round):
        counters[i] = 0
    counters[NEED_PARTICLES] = need_p
    counters[NEED_CLUSTERS] = need_c
    counters[OUTLIER_HINT] = 0
    counters[OUTLIER_ROWS] = 0
    counters[DEFERRED] = 0
    counters[ROUND] = counters[ROUND] + 1


@wp.kernel
def finish_rounds(counters: wp.array(dtype=int)):
    """After the last round (one thread): `CHANGED` says whether any round changed the topology."""
    if counters[STEP_CHANGED] != 0 and counters[CHANGED] == 0:
        counters[CHANGED] = 1


@wp.kernel
def chosen_flags(t: Members, w: Work):
    """Per live cluster: 1 for a chosen cluster, and its member count (the bound on the clones
    its split can make)."""
    c = wp.tid()
    if c >= t.active[CLUSTERS]:
        return
    chosen = w.status[c] == CHOSEN_CANDIDATE
    w.cluster_flag[c] = 1 if chosen else 0
    w.cluster_value[c] = t.cluster_offsets[c + 1] - t.cluster_offsets[c] if chosen else 0


@wp.kernel
def chosen_order(t: Members, w: Work):
    """Profile reference_2016, per chosen cluster (after the scan of `chosen_flags`): its rank
    among the chosen ones in the reference's order of processing (ascending excess, ties by
    cluster id, `better`) into `cluster_scan`, so the new halves are appended as the
    reference appends them (the order of the self-collision pairs follows the indices)."""
    c = wp.tid()
    if c >= t.active[CLUSTERS] or w.status[c] != CHOSEN_CANDIDATE:
        return
    rank = int(0)
    for d in range(t.active[CLUSTERS]):
        if d != c and w.status[d] == CHOSEN_CANDIDATE and better(d, c, w.excess, 1):
            rank += 1
    w.cluster_scan[c] = rank


@wp.kernel
def split_fits(t: Members, w: Work, particle_capacity: int, cluster_capacity: int):
    """Whether this step's splits fit the buffers (one thread); else record what they need."""
    n = w.counters[CHOSEN]
    need_c = t.active[CLUSTERS] + n
    need_p = t.active[PARTICLES] + w.counters[CLONE_BOUND]
    if n > 0 and need_c <= cluster_capacity and need_p <= particle_capacity:
        w.counters[GO] = 1
    elif n > 0:
        w.counters[NEED_CLUSTERS] = need_c
        w.counters[NEED_PARTICLES] = need_p


@wp.kernel
def split_clusters(t: Members, r: Rows, w: Work, x: wp.array(dtype=wp.vec3),
                   stretch: wp.array(dtype=float), stretch_dir: wp.array(dtype=wp.vec3), step: wp.array(dtype=StepRow),
                   material: wp.array(dtype=MaterialRow), threshold: float):
    """Split every chosen cluster c (one block each) by the plane through its centre of mass
    with the candidate normal (§9.2): members with (x - xbar).n >= 0 move to c' = C + rank.
    Writes the halves' centres, rest offsets, member counts, masses and A_qq ranks, the
    members' positions within their half, the event data, c's state rows into c', and the
    outlier test of the members against their half (`member_outlier`). A chosen cluster with an
    empty side is not split: its c' slot becomes an empty cluster that culling drops."""
    c, lane = wp.tid()
    if c >= t.active[CLUSTERS] or w.counters[GO] == 0 or w.status[c] != CHOSEN_CANDIDATE:
        return
    n = wp.vec3d(stretch_dir[c])
    norm = wp.length(n)
    ok = norm > wp.float64(0.0) and wp.isfinite(norm)
    if ok:
        n = n / norm
    xbar = w.com[c]
    start = t.cluster_offsets[c]
    end = t.cluster_offsets[c + 1]
    # sides and the members' ranks within their side
    pos_before = int(0)
    neg_before = int(0)
    base = start
    while base < end:
        m = base + lane
        side = int(0)
        if m < end and ok:
            if wp.dot(wp.vec3d(x[t.member_particle[m]]) - xbar, n) >= wp.float64(0.0):
                side = 1
        prefix, total = block_exclusive_count(side)
        if m < end:
            if side == 1:
                w.member_rank[m] = pos_before + prefix
            else:
                w.member_rank[m] = neg_before + (lane - prefix)
        valid = wp.min(wp.block_dim(), end - base)
        pos_before += total
        neg_before += valid - total
        base += wp.block_dim()
    if not ok or pos_before == 0 or neg_before == 0:
        if lane == 0:  # (not split: the c' slot stays an empty cluster until culling drops it)
            hole = t.active[CLUSTERS] + w.cluster_scan[c]
            w.touched[hole] = 1
            w.new_count[hole] = 0
            w.new_mass[hole] = 0.0
            w.new_rank[hole] = 0
            w.parent[hole] = hole
        return
    c_new = t.active[CLUSTERS] + w.cluster_scan[c]
    # per-side sums: mass, centre, rest centre
    m0 = wp.float64(0.0)
    m1 = wp.float64(0.0)
    x0 = wp.vec3d(0.0)
    x1 = wp.vec3d(0.0)
    r0 = wp.vec3d(0.0)
    r1 = wp.vec3d(0.0)
    m = start + lane
    while m < end:
        p = t.member_particle[m]
        mu = wp.float64(t.member_mass[m])
        xp = wp.vec3d(x[p])
        rp = wp.vec3d(t.rest_positions[p])
        if wp.dot(xp - xbar, n) >= wp.float64(0.0):
            t.member_cluster[m] = c_new
            m1 += mu
            x1 += mu * xp
            r1 += mu * rp
        else:
            m0 += mu
            x0 += mu * xp
            r0 += mu * rp
        m += wp.block_dim()
    m0 = block_sum(m0)
    m1 = block_sum(m1)
    x0 = block_sum(x0)
    x1 = block_sum(x1)
    r0 = block_sum(r0)
    r1 = block_sum(r1)
    rb0 = r0 / m0
    rb1 = r1 / m1
    # rest offsets of the halves, their A_qq (for the rank test of culling), the outlier test
    com0 = x0 / m0
    com1 = x1 / m1
    limit = (1.0 + material[t.cluster_body[c]][MAX_STRETCH]) * threshold
    a0 = wp.mat33d(wp.float64(0.0))
    a1 = wp.mat33d(wp.float64(0.0))
    n_out = int(0)
    m = start + lane
    while m < end:
        mu = wp.float64(t.member_mass[m])
        p = t.member_particle[m]
        rp = wp.vec3d(t.rest_positions[p])
        com = com0
        half_limit = limit
        if t.member_cluster[m] == c_new:
            q = rp - rb1
            a1 += mu * wp.outer(q, q)
            com = com1
            if pos_before < 2:
                half_limit = 0.0  # (a single member is its half's centre: no outliers)
        else:
            q = rp - rb0
            a0 += mu * wp.outer(q, q)
            if neg_before < 2:
                half_limit = 0.0
        q32 = wp.vec3(q)
        t.member_rest_offset[m] = q32
        flag = 0
        if is_outlier(wp.vec3d(x[p]), com, q32, half_limit):
            flag = 1
            n_out += 1
        w.member_outlier[m] = flag
        m += wp.block_dim()
    a0 = block_sum(a0)
    a1 = block_sum(a1)
    n_out = block_sum(n_out)
    if lane == 0:
        rank0, inv0 = sym_rank_and_pinv(a0, m0)
        rank1, inv1 = sym_rank_and_pinv(a1, m1)
        w.partner[c] = c_new
        w.parent[c_new] = c
        w.touched[c] = 1
        w.touched[c_new] = 1
        w.com[c] = com0
        w.com[c_new] = com1
        if n_out > 0:
            wp.atomic_add(w.counters, OUTLIER_HINT, n_out)
        w.new_count[c] = neg_before
        w.new_count[c_new] = pos_before
        w.new_mass[c] = float(m0)
        w.new_mass[c_new] = float(m1)
        w.new_rank[c] = rank0
        w.new_rank[c_new] = rank1
        w.event_location[c] = wp.vec3(xbar)
        w.event_normal[c] = wp.vec3(n)
        w.event_stretch[c] = stretch[c]
        # c' inherits c's state; both halves restart their toughness clock (and wait)
        copy_cluster(t, r, c, t, r, c_new)
        # the halves are each other's sibling; profile reference_2016: each proxy gets the
        # split plane through the old rest centre of mass, on its own side (normal n_r in rest
        # space, `cluster_centres`; 2016: (n_r, -n_r . rbar) for c, the opposite for c')
        r.sibling[c] = c_new
        r.sibling[c_new] = c
        nr = w.plane_normal[c]
        if wp.length(nr) > 0.0:
            offset = float(wp.dot(wp.vec3d(nr), (r0 + r1) / (m0 + m1)))
            count = r.proxy_plane_count[c]
            planes, n_planes = add_proxy_plane(r.proxy_planes[c], count, nr, -offset)
            r.proxy_planes[c] = planes
            r.proxy_plane_count[c] = n_planes
            planes, n_planes = add_proxy_plane(r.proxy_planes[c_new], count, -nr, offset)
            r.proxy_planes[c_new] = planes
            r.proxy_plane_count[c_new] = n_planes
            if n_planes == count:
                wp.atomic_add(w.counters, PLANES_DROPPED, 1)
        r.clock[c] = 0.0
        r.clock[c_new] = 0.0
        if step[0][DELAY_REPEATED] != 0.0:
            r.just_fractured[c] = 1
            r.just_fractured[c_new] = 1
        wp.atomic_add(w.counters, SPLITS, 1)
        wp.atomic_add(w.counters, CHANGED, 1)


@wp.kernel
def clone_count(t: Members, x: wp.array(dtype=wp.vec3), w: Work):
    """Crack propagation (§9.3), per split cluster c (one block; the members of its CSR range,
    now in c or c'): a particle whose other clusters have their centre on the other side of the
    plane gets one clone taking those memberships (marked in `member_flag`); `clone_flag` = 1
    for a particle that is cloned (the split clusters are particle-disjoint: each particle is
    visited once; `clone_apply` clears the flags again, so they are 0 outside this pass);
    `split_member` = 1 for every particle of the cluster (cleared by `particle_keep`)."""
    c, lane = wp.tid()
    if c >= t.active[CLUSTERS] or w.partner[c] < 0:
        return
    xbar = wp.vec3d(w.event_location[c])
    n = wp.vec3d(w.event_normal[c])
    m = t.cluster_offsets[c] + lane
    while m < t.cluster_offsets[c + 1]:
        p = t.member_particle[m]
        side = int(0)
        if t.member_cluster[m] != c:
            side = 1
        moved = int(0)
        for j in range(t.particle_offsets[p], t.particle_offsets[p + 1]):
            k = t.particle_members[j]
            w.member_flag[k] = 0
            d = t.member_cluster[k]
            if w.partner[w.parent[d]] < 0:
                far = int(0)
                if wp.dot(w.com[d] - xbar, n) >= wp.float64(0.0):
                    far = 1
                if far != side:
                    w.member_flag[k] = 1
                    moved += 1
        if moved > 0:
            w.clone_flag[p] = 1
        w.split_member[p] = 1
        m += wp.block_dim()


@wp.func
def copy_particle(src_t: Members, src_r: Rows, i: int, dst_t: Members, dst_r: Rows, j: int):
    """The rows that travel with a particle (state and rest data; not its mass), i -> j."""
    dst_r.q[j] = src_r.q[i]
    dst_r.qd[j] = src_r.qd[i]
    dst_r.flags[j] = src_r.flags[i]
    dst_r.fragment[j] = src_r.fragment[i]
    dst_t.rest_positions[j] = src_t.rest_positions[i]
    dst_t.particle_radius[j] = src_t.particle_radius[i]
    dst_t.particle_body[j] = src_t.particle_body[i]
    dst_r.lineage[j] = src_r.lineage[i]


@wp.func
def copy_cluster(src_t: Members, src_r: Rows, c: int, dst_t: Members, dst_r: Rows, d: int):
    """The rows that travel with a cluster (its body and state), c -> d."""
    dst_t.cluster_body[d] = src_t.cluster_body[c]
    dst_r.fp[d] = src_r.fp[c]
    dst_r.fp_new[d] = src_r.fp_new[c]
    dst_r.hardening_new[d] = src_r.hardening_new[c]
    dst_r.hardening[d] = src_r.hardening[c]
    dst_r.toughness_scale[d] = src_r.toughness_scale[c]
    dst_r.clock[d] = src_r.clock[c]
    dst_r.just_fractured[d] = src_r.just_fractured[c]
    dst_r.piece[d] = src_r.piece[c]
    dst_r.pending[d] = src_r.pending[c]
    dst_r.sibling[d] = src_r.sibling[c]
    dst_r.proxy_centre[d] = src_r.proxy_centre[c]
    dst_r.proxy_planes[d] = src_r.proxy_planes[c]
    dst_r.proxy_plane_count[d] = src_r.proxy_plane_count[c]


@wp.func
def copy_rest_data(src: Members, c: int, dst: Members, d: int):
    """A cluster's rest data (`rederive_clusters`' outputs), c -> d."""
    dst.cluster_mass[d] = src.cluster_mass[c]
    dst.cluster_mass64[d] = src.cluster_mass64[c]
    dst.cluster_mq[d] = src.cluster_mq[c]
    dst.cluster_aqq_inv[d] = src.cluster_aqq_inv[c]
    dst.cluster_width[d] = src.cluster_width[c]
    dst.cluster_rank[d] = src.cluster_rank[c]
    dst.cluster_derived[d] = src.cluster_derived[c]


@wp.kernel
def clone_apply(t: Members, r: Rows, w: Work):
    """Per split cluster (one block): create the clones `clone_count` flagged among its particles
    at N + rank (parent order, the scan of `clone_flag`), re-point the memberships they take
    (all in clusters that were not split) and clear the flags."""
    c, lane = wp.tid()
    if c >= t.active[CLUSTERS] or w.partner[c] < 0:
        return
    m = t.cluster_offsets[c] + lane
    while m < t.cluster_offsets[c + 1]:
        p = t.member_particle[m]
        if w.clone_flag[p] != 0:
            w.clone_flag[p] = 0
            clone = t.active[PARTICLES] + w.particle_scan[p]
            copy_particle(t, r, p, t, r, clone)
            w.root[clone] = p
            for j in range(t.particle_offsets[p], t.particle_offsets[p + 1]):
                k = t.particle_members[j]
                if w.member_flag[k] != 0:
                    t.member_particle[k] = clone
        m += wp.block_dim()


# -- 3. every step: outliers, culling, particles in no cluster ---------------------------------
@wp.kernel
def outlier_mark(t: Members, w: Work):
    """Outliers (§9.5), over the memberships that failed the test (`member_outlier`, in the
    cluster pass and `split_clusters`; after the split clones), one block per cluster of the
    change's CSR ranges: a membership of a particle in more than one cluster that failed the
    test is split off into a clone of its own; when all of a particle's memberships failed, the
    one of its highest cluster stays (`outlier_keep`). The particle's first failed membership
    (in its CSR row, which no lane changes here) counts them for it in `outlier_count` (0
    outside this pass and `particle_keep`, which clears it). Returns at once in a step whose
    count `OUTLIER_HINT` is 0 (launched unconditionally on a GPU: cheaper than a conditional
    graph node for one launch, `conditional.run_if`)."""
    c, lane = wp.tid()
    if c >= t.active[CLUSTERS] or w.counters[OUTLIER_HINT] == 0 or w.counters[DEFERRED] != 0:
        return  # (DEFERRED: outliers after the step's last splits)
    m = t.cluster_offsets[c] + lane
    while m < t.cluster_offsets[c + 1]:
        if w.member_outlier[m] != 0:
            p = t.member_particle[m]
            rt = root_of(p, t, w)
            first = int(-1)
            deg = int(0)
            n_out = int(0)
            top = int(-1)
            top_cluster = int(-1)
            for j in range(t.particle_offsets[rt], t.particle_offsets[rt + 1]):
                k = t.particle_members[j]
                if t.member_particle[k] == p:
                    deg += 1
                    if w.member_outlier[k] != 0:
                        if first < 0:
                            first = k
                        n_out += 1
                        if t.member_cluster[k] > top_cluster:
                            top_cluster = t.member_cluster[k]
                            top = k
            if first == m:
                keep = int(-1)
                if deg < 2:
                    n_out = 0
                elif n_out == deg:
                    keep = top
                    n_out -= 1
                if n_out > 0:
                    w.outlier_count[p] = n_out
                    w.outlier_keep[p] = keep
                    w.counters[OUTLIER_ROWS] = t.active[PARTICLES] + w.counters[CLONES]  # (the same value from all)
                    wp.atomic_add(w.counters, CHANGED, 1)
        m += wp.block_dim()


@wp.kernel
def outlier_fits(t: Members, w: Work, particle_capacity: int):
    """Keep the outlier clones only if there are any this step (`outlier_mark` ran) and they
    fit the particle buffer (one thread)."""
    n = t.active[PARTICLES] + w.counters[CLONES] + w.counters[OUTLIERS]
    if w.counters[OUTLIER_HINT] == 0:
        w.counters[OUTLIERS] = 0
    elif n > particle_capacity:
        w.counters[NEED_PARTICLES] = wp.max(w.counters[NEED_PARTICLES], n)
        w.counters[OUTLIERS] = 0


@wp.kernel
def cull_check(t: Members, w: Work, min_size: int, min_mass: float):
    """Culling (§9.6), per cluster (after the splits): a half made by this step's splits with
    fewer than `min_size` members, a rank < 2 rest shape or a mass <= `min_mass` [kg] (only a
    split changes a cluster's members, so the other clusters are as they were accepted; a
    runtime change of the minimum size applies to the halves made from then on).
    `cluster_flag` = 1 for a cluster that stays, `cluster_value` its member count; `performed`
    = 1 for a cluster split this step (the live clusters before the change; scanned into
    `event_rank`)."""
    c = wp.tid()
    if c >= t.active[CLUSTERS] + w.counters[CHOSEN]:  # (the rows the scans of the flags cover)
        return
    w.cluster_flag[c] = 0
    w.cluster_value[c] = 0
    if c < t.active[CLUSTERS]:
        w.performed[c] = 0
        if w.partner[c] >= 0 and w.parent[c] == c:
            w.performed[c] = 1
    if c >= t.active[CLUSTERS] + w.counters[CHOSEN] * w.counters[GO]:
        return
    count = t.cluster_offsets[c + 1] - t.cluster_offsets[c]
    if w.touched[c] != 0 and (w.new_count[c] < min_size or w.new_rank[c] < 2 or w.new_mass[c] <= min_mass):
        wp.atomic_add(w.counters, CULLED, 1)
        wp.atomic_add(w.counters, CHANGED, 1)
    else:
        w.cluster_flag[c] = 1
        w.cluster_value[c] = w.new_count[c] if w.touched[c] != 0 else count


@wp.func
def keep_particle(t: Members, w: Work, p: int, rt: int):
    """Whether particle p (memberships listed in the CSR row of rt) stays: one of its clusters
    stays (`particle_flag`); its surviving membership count (`particle_value`) and the factor
    re-normalising those memberships' effective masses to its mass (`particle_scale`)."""
    w.particle_fast[p] = 0
    w.particle_flag[p] = 0
    w.particle_value[p] = 0
    total = float(0.0)
    kept = float(0.0)
    n_kept = int(0)
    for j in range(t.particle_offsets[rt], t.particle_offsets[rt + 1]):
        k = t.particle_members[j]
        if t.member_particle[k] == p:
            mu = t.member_mass[k]
            total += mu
            if w.cluster_flag[t.member_cluster[k]] != 0:
                kept += mu
                n_kept += 1
    if n_kept > 0:
        w.particle_flag[p] = 1
        w.particle_value[p] = n_kept
        w.particle_scale[p] = total / kept
    else:
        wp.atomic_add(w.counters, REMOVED, 1)


@wp.kernel
def particle_keep(t: Members, r: Rows, w: Work):
    """Per particle before the outlier clones (after culling): its outlier clones, counted by
    `outlier_mark`, at N1 + rank (parent order, then the parent's membership order; one
    membership each), then whether it and each of its clones stays (`keep_particle`, once
    every membership of the particle is in place). A particle the change left alone (no
    member of a split cluster, whose halves are the only clusters culling drops, no clone,
    no outlier clone) keeps all its memberships: it stays with the mass it has (a factor of
    exactly 1, the sum over its memberships divided by itself), `particle_fast` = 1 (a
    particle in no cluster, only at upload, goes)."""
    p = wp.tid()
    n_live = t.active[PARTICLES] + w.counters[CLONES]
    if p >= n_live:
        return
    n_out = w.outlier_count[p]
    if n_out != 0:
        w.outlier_count[p] = 0
    outliers = n_out != 0 and w.counters[OUTLIERS] != 0
    if p < t.active[PARTICLES]:
        split = w.split_member[p]
        if split != 0:
            w.split_member[p] = 0
        elif not outliers:
            n = t.particle_offsets[p + 1] - t.particle_offsets[p]
            w.particle_value[p] = n
            if n > 0:
                w.particle_flag[p] = 1
                w.particle_scale[p] = 1.0
                w.particle_fast[p] = 1
            else:
                w.particle_flag[p] = 0
                w.particle_fast[p] = 0
                wp.atomic_add(w.counters, REMOVED, 1)
            return
    rt = root_of(p, t, w)
    if outliers:
        clone = n_live + w.particle_scan[p]
        for j in range(t.particle_offsets[rt], t.particle_offsets[rt + 1]):
            k = t.particle_members[j]
            if t.member_particle[k] == p and w.member_outlier[k] != 0 and k != w.outlier_keep[p]:
                copy_particle(t, r, p, t, r, clone)
                w.root[clone] = rt
                t.member_particle[k] = clone
                keep_particle(t, w, clone, rt)
                clone += 1
    keep_particle(t, w, p, rt)


# -- 4. compaction ------------------------------------------------------------------------------
@wp.kernel
def scatter_members(t: Members, w: Work, st: Members):
    """Each surviving membership to its place in the compacted cluster CSR (clusters in order,
    members in their old order within a cluster, a split half's in `member_rank` order) in the
    staged arrays `st`, with its compacted particle, cluster, re-normalised effective mass and
    rest offset; `member_target` = that place (-1: culled). A cluster whose effective masses
    change is marked in `cluster_dirty` (after `scatter_clusters`)."""
    k = wp.tid()
    if k >= t.active[MEMBERS]:
        return
    w.member_target[k] = -1
    d = t.member_cluster[k]
    if w.cluster_flag[d] == 0:
        return
    nd = w.cluster_scan[d]
    rank = k - t.cluster_offsets[d]
    if w.touched[d] != 0:
        rank = w.member_rank[k]
    pos = w.cluster_scan2[d] + rank
    p = t.member_particle[k]
    scale = w.particle_scale[p]
    st.member_particle[pos] = w.particle_scan[p]
    st.member_cluster[pos] = nd
    st.member_mass[pos] = t.member_mass[k] * scale
    st.member_rest_offset[pos] = t.member_rest_offset[k]
    if scale != 1.0:  # (the cluster's rest data change with its effective masses)
        w.cluster_dirty[nd] = 1
    w.member_target[k] = pos


@wp.kernel
def gather_particles(t: Members, r: Rows, w: Work, st: Members, sr: Rows):
    """Each surviving particle to its compacted row of the staged arrays: its state and rest
    rows (only where the row moves: the compaction keeps the rows before the first removed
    particle where they are, `commit_particles`), its memberships' places in ascending cluster
    order (particle CSR) and its mass as the sum of their effective masses. A particle the
    change left alone (`particle_fast`) keeps its memberships and their order."""
    p = wp.tid()
    n_live = t.active[PARTICLES] + w.counters[CLONES] + w.counters[OUTLIERS]
    if p >= n_live or w.particle_flag[p] == 0:
        return
    i = w.particle_scan[p]
    start = w.particle_scan2[p]
    st.particle_offsets[i] = start
    if i == w.counters[KEPT_PARTICLES] - 1:
        st.particle_offsets[i + 1] = start + w.particle_value[p]
    if i != p:
        copy_particle(t, r, p, st, sr, i)
    mass = float(0.0)
    if w.particle_fast[p] != 0:
        first = t.particle_offsets[p]
        for j in range(first, t.particle_offsets[p + 1]):
            pos = w.member_target[t.particle_members[j]]
            st.particle_members[start + j - first] = pos
            mass += st.member_mass[pos]
        st.particle_mass[i] = mass
        return
    rt = root_of(p, t, w)
    n = int(0)
    for j in range(t.particle_offsets[rt], t.particle_offsets[rt + 1]):
        k = t.particle_members[j]
        if t.member_particle[k] == p and w.member_target[k] >= 0:
            pos = w.member_target[k]
            key = st.member_cluster[pos]
            # insertion into the sorted run [start, start + n)
            h = start + n
            while h > start and st.member_cluster[st.particle_members[h - 1]] > key:
                st.particle_members[h] = st.particle_members[h - 1]
                h -= 1
            st.particle_members[h] = pos
            n += 1
    for h in range(start, start + n):
        mass += st.member_mass[st.particle_members[h]]
    st.particle_mass[i] = mass


@wp.kernel
def scatter_clusters(t: Members, r: Rows, w: Work, st: Members, sr: Rows):
    """Each surviving cluster's rows and rest data to its compacted index (its sibling's index
    too: -1 when culled), and the compacted CSR offsets; `cluster_dirty` (compacted index) = 1
    for a split half and a cluster not derived on the device yet (before `gather_particles`,
    which adds the clusters whose effective masses change)."""
    c = wp.tid()
    if c >= t.active[CLUSTERS] + w.counters[CHOSEN] or w.cluster_flag[c] == 0:
        return
    nc = w.cluster_scan[c]
    st.cluster_offsets[nc] = w.cluster_scan2[c]
    if nc == w.counters[KEPT_CLUSTERS] - 1:
        st.cluster_offsets[nc + 1] = w.counters[KEPT_MEMBERS]
    copy_cluster(t, r, c, st, sr, nc)
    copy_rest_data(t, c, st, nc)
    w.cluster_dirty[nc] = 0
    if w.touched[c] != 0 or t.cluster_derived[c] == 0:
        w.cluster_dirty[nc] = 1
    s = r.sibling[c]
    sr.sibling[nc] = -1
    if s >= 0:
        if w.cluster_flag[s] != 0:
            sr.sibling[nc] = w.cluster_scan[s]


@wp.kernel
def commit_particles(t: Members, r: Rows, st: Members, sr: Rows, w: Work):
    """The staged particle rows and particle CSR offsets back into the live arrays (the state
    and rest rows only where they moved: row i stays where particle i is kept at i)."""
    i = wp.tid()
    n = w.counters[KEPT_PARTICLES]
    if i > n:
        return
    t.particle_offsets[i] = st.particle_offsets[i] if i > 0 else 0
    if i < n:
        t.particle_mass[i] = st.particle_mass[i]
        if w.particle_flag[i] == 0 or w.particle_scan[i] != i:
            copy_particle(st, sr, i, t, r, i)


@wp.kernel
def commit_clusters(t: Members, r: Rows, st: Members, sr: Rows, w: Work):
    """The staged cluster rows and cluster CSR offsets back into the live arrays."""
    c = wp.tid()
    n = w.counters[KEPT_CLUSTERS]
    if c > n:
        return
    t.cluster_offsets[c] = st.cluster_offsets[c] if c > 0 else 0
    if c < n:
        copy_cluster(st, sr, c, t, r, c)
        copy_rest_data(st, c, t, c)


@wp.kernel
def commit_counts(t: Members, w: Work):
    """The new live counts (one thread)."""
    t.active[PARTICLES] = w.counters[KEPT_PARTICLES]
    t.active[CLUSTERS] = w.counters[KEPT_CLUSTERS]
    t.active[MEMBERS] = w.counters[KEPT_MEMBERS]
    w.counters[LIVE_PARTICLES] = w.counters[KEPT_PARTICLES]
    w.counters[LIVE_CLUSTERS] = w.counters[KEPT_CLUSTERS]
    w.counters[LIVE_MEMBERS] = w.counters[KEPT_MEMBERS]


@wp.kernel
def rederive_clusters(t: Members, st: Members, w: Work):
    """The staged memberships of every live cluster (after `commit_clusters` and
    `commit_counts`) back into the live arrays (and the same range of the particle CSR: the
    clusters' ranges cover it once) with their effective shares mu/m, then the rest data of a
    cluster marked in `cluster_dirty` from them (ALGORITHM.md §5, 2016: q_ic = r_i - rbar_c):
    mass M (float32 and the float64 sum of the stored float32 mu), rest offsets, sum mu q,
    width h_c = max |q|, A_qq's pseudo-inverse and rank. Another cluster's are those computed
    here before from the same memberships (`TopologyArrays.cluster_derived`): its rest offsets
    come back from the staged arrays, the rest from `commit_clusters`. One block per live
    cluster."""
    c, lane = wp.tid()
    if c >= t.active[CLUSTERS]:
        return
    start = t.cluster_offsets[c]
    end = t.cluster_offsets[c + 1]
    dirty = w.cluster_dirty[c]
    mass = wp.float64(0.0)
    sr = wp.vec3d(0.0)
    m = start + lane
    while m < end:
        t.member_particle[m] = st.member_particle[m]
        t.member_cluster[m] = st.member_cluster[m]
        t.member_mass[m] = st.member_mass[m]
        t.particle_members[m] = st.particle_members[m]
        p = t.member_particle[m]
        mu = t.member_mass[m]
        t.member_share[m] = mu / t.particle_mass[p]
        if dirty != 0:
            mass += wp.float64(mu)
            sr += wp.float64(mu) * wp.vec3d(t.rest_positions[p])
        else:
            t.member_rest_offset[m] = st.member_rest_offset[m]
        m += wp.block_dim()
    if dirty == 0:
        return
    mass = block_sum(mass)
    sr = block_sum(sr)
    rbar = sr / mass
    mq = wp.vec3d(0.0)
    aqq = wp.mat33d(wp.float64(0.0))
    width = float(0.0)
    m = start + lane
    while m < end:
        q = wp.vec3(wp.vec3d(t.rest_positions[t.member_particle[m]]) - rbar)
        t.member_rest_offset[m] = q
        mu64 = wp.float64(t.member_mass[m])
        qd = wp.vec3d(q)
        mq += mu64 * qd
        aqq += mu64 * wp.outer(qd, qd)
        width = wp.max(width, wp.length(q))
        m += wp.block_dim()
    mq = block_sum(mq)
    aqq = block_sum(aqq)
    width = block_max(width)
    if lane == 0:
        rank, inv = sym_rank_and_pinv(aqq, mass)
        t.cluster_mass[c] = float(mass)
        t.cluster_mass64[c] = mass
        t.cluster_mq[c] = mq
        t.cluster_aqq_inv[c] = wp.mat33(inv)
        t.cluster_width[c] = width
        t.cluster_rank[c] = rank
        t.cluster_derived[c] = 1


@wp.kernel
def write_events(t: Members, w: Work, sim_time: wp.array(dtype=float), events: wp.array(dtype=Event)):
    """One event per split of this step into the ring (`EVENT_HEAD` + its rank in cluster
    order, `event_rank`), with the halves' compacted indices (-1 for a culled half); reads
    the cull flags and compacted indices (`cluster_flag`, `cluster_scan`)."""
    c = wp.tid()
    if c >= t.active[CLUSTERS] or w.partner[c] < 0 or w.parent[c] != c:
        return
    slot = (w.counters[EVENT_HEAD] + w.event_rank[c]) % events.shape[0]
    half = w.partner[c]
    e = Event()
    e.cluster = -1
    e.new_cluster = -1
    if w.cluster_flag[c] != 0:
        e.cluster = w.cluster_scan[c]
    if w.cluster_flag[half] != 0:
        e.new_cluster = w.cluster_scan[half]
    e.location = w.event_location[c]
    e.normal = w.event_normal[c]
    e.stretch = w.event_stretch[c]
    e.step = w.counters[STEP]
    e.time = sim_time[0]
    events[slot] = e


@wp.kernel
def advance_event_head(w: Work):
    w.counters[EVENT_HEAD] = w.counters[EVENT_HEAD] + w.counters[SPLITS]
