"""Particle clustering for clustered shape matching (ALGORITHM.md section 4), in NumPy.

Two entry points:

* `cluster_particles(positions, masses, spec)` -- the reference clustering, driven by a
  `ClusteringSpec`:

  - ``fuzzy`` (default, reference algorithm 0): k-means seeding (section 4.3), then the
    weighted fuzzy iteration of section 4.5 (range query at every centre, "blackhole" pull of
    uncovered particles to their nearest centre, weighted-COM centre update; at least 5 and
    at most ``max_iterations`` iterations; converged when no member count changed, no
    particle needed the blackhole and no centre moved by more than 0.1 % of h).
  - ``kmeans`` (section 4.4): k-means centres + one range query.
  - ``random`` (section 4.2): repeatedly seed a cluster at a random uncovered particle.

  A failed attempt (a particle left uncovered, or no convergence) is retried with
  ``n_clusters <- ceil(1.25 n_clusters)`` and ``h <- 1.25 h`` (section 4.6), clamped to
  ``n_clusters_max`` / ``neighbor_radius_max`` (and to N); `ClusteringError` is raised when
  both are already at their maxima or after `MAX_ATTEMPTS` attempts.

* `grid_clusters(positions, masses, cell_size, radius, kernel)` -- a fast path for large
  bodies (10^6 particles and more): one cluster per occupied cell of a regular lattice,
  centred at the cell centre, members = every particle within ``radius`` of the centre.
  Vectorised with a sorted-cell spatial hash; no iteration.

Final membership is always a range query at the final centres: particle i is a member of
cluster c iff ``|x_i - c| <= h`` (inclusive) **and** its kernel weight is > 0 (the poly6 kernel
is 0 on the boundary sphere; such memberships would carry no mass and are left out). Clusters
without members are dropped. Members are listed in ascending particle order.

Deviations from the reference (documented choices, ALGORITHM.md section 17):

* Deterministic for a given seed (``numpy.random.default_rng(seed)``); no hash-order
  dependence. Results are not meant to match the reference's Mersenne-twister draws.
* Empty k-means clusters are reseeded with the particles farthest from their assigned
  centres (decision 7) instead of producing NaN centres. A fuzzy centre that captures no
  particle keeps its position (it is dropped at the end if still empty).
* ``n_clusters > N`` is clamped to N with a `UserWarning` (the reference requires N >= n).
* A fuzzy attempt that has stalled -- particles still need the blackhole but member counts
  and centres have not changed (beyond the convergence tolerance) for `STALL_PATIENCE`
  iterations -- fails early instead of spinning until ``max_iterations``: the iteration is
  (numerically) at a fixed point and cannot converge.
* The ``random`` algorithm honours the kernel setting (the reference always uses box
  weights, pitfall 11; pass ``kernel="box"`` to reproduce that). It ignores ``n_clusters``.
* The fcm kernel (4) is not offered.

Performance (shared 2-core CPU, NumPy only): the 20k-particle reference heart (100 clusters,
h = 0.09 m, fuzzy) takes about 1 s (279 fuzzy iterations); `grid_clusters` takes about 2 s
and 0.5 GB for 10^6 particles (~200 per cell), 6-9 s and 1.8 GB for 4 * 10^6.
Nearest-centre queries (k-means, blackhole) are chunked brute force, O(N C): fine for the
reference scenes (C up to a few thousand); use `grid_clusters` for 10^4+ clusters.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

from csm_ros.spec.scene import ClusterSet, ClusteringSpec

#: Kernels offered (ALGORITHM.md 4.1); fcm (4) is not offered (decision 7).
KERNELS = ("invsq", "box", "poly6", "blend")
#: Clustering algorithms offered (ALGORITHM.md 4.2-4.5).
ALGORITHMS = ("fuzzy", "kmeans", "random")
#: Absolute epsilon of the invsq kernel [m^2] (as in the reference; scene-scale dependent).
INVSQ_EPSILON = 1e-4
#: Fuzzy iterations always run at least this many times (reference).
MIN_FUZZY_ITERATIONS = 5
#: A centre move below sqrt(CONVERGENCE_TOL) * h counts as converged (0.1 % of h).
CONVERGENCE_TOL = 1e-6
#: Retry-loop growth factor for n_clusters and h (section 4.6).
RETRY_GROWTH = 1.25
#: Total attempts (first try + retries) before giving up.
MAX_ATTEMPTS = 21
#: Consecutive stalled fuzzy iterations after which an attempt fails early.
STALL_PATIENCE = 10
#: Safety cap on Lloyd (k-means) iterations; Lloyd's method terminates long before this.
MAX_KMEANS_ITERATIONS = 10000
#: Fuzzy-iteration candidate lists cover h (1 + VERLET_SKIN) (see `_fuzzy`).
VERLET_SKIN = 0.25
#: Element budget of one chunk of a brute-force distance matrix.
_CHUNK_ELEMENTS = 1 << 21


class ClusteringError(ValueError):
    """Clustering failed (e.g. some particle could not be covered within the limits)."""


@dataclass
class ClusteringInfo:
    """Diagnostics of a `cluster_particles` run.

    Attributes:
        centres: float64 [C, 3] final centres [m] of the returned clusters (same order).
        iterations: fuzzy (or k-means for ``kmeans``; clusters seeded for ``random``)
            iterations of the successful attempt.
        attempts: number of attempts (1 = the first try succeeded).
        n_clusters: n_clusters used by the successful attempt (before empty ones are dropped).
        neighbor_radius: radius h [m] used by the successful attempt.
    """

    centres: np.ndarray
    iterations: int
    attempts: int
    n_clusters: int
    neighbor_radius: float


# --------------------------------------------------------------------------------------------
# kernels


def kernel_weights(d2: np.ndarray, h: float, kernel: str, kernel_weight: float = 2.0) -> np.ndarray:
    """Raw kernel weights (ALGORITHM.md 4.1) for squared centre-particle distances.

    Args:
        d2: float64 [...] squared distances |c - x|^2 [m^2].
        h: clustering radius [m].
        kernel: ``invsq`` (1 / (d^2 + 1e-4)), ``box`` (1), ``poly6``
            (315 / (64 pi h^9) (h^2 - d^2)^3) or ``blend`` (poly6 + kernel_weight).
        kernel_weight: blend constant beta (dimensionless, added to poly6).

    Returns:
        float64 array of the shape of `d2`. poly6/blend are evaluated for d <= h only
        (callers pass range-query results); poly6 is 0 at d = h.
    """
    d2 = np.asarray(d2, dtype=np.float64)
    if kernel == "invsq":
        return 1.0 / (d2 + INVSQ_EPSILON)
    if kernel == "box":
        return np.ones_like(d2)
    if kernel in ("poly6", "blend"):
        diff = np.maximum(h * h - d2, 0.0)
        w = (315.0 / (64.0 * math.pi * h**9)) * diff * diff * diff
        if kernel == "blend":
            w = w + float(kernel_weight)
        return w
    raise ValueError(_kernel_message(kernel))


def _kernel_message(kernel: str) -> str:
    if kernel == "fcm":
        return "kernel 'fcm' (reference kernel 4) is not offered (ALGORITHM.md decision 7)"
    return f"unknown clustering kernel {kernel!r}; expected one of {', '.join(KERNELS)}"


# --------------------------------------------------------------------------------------------
# spatial queries


class _CellGrid:
    """Points hashed into cubic cells of edge `cell` (sorted-cell layout) for range queries.

    Args:
        points: float64 [N, 3] [m].
        cell: cell edge [m]; range queries with radius <= cell visit 3x3x3 cells.
    """

    _OFFSETS = np.array(
        [(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)], dtype=np.int64
    )

    def __init__(self, points: np.ndarray, cell: float):
        self.points = points
        self.cell = float(cell)
        self.lo = points.min(axis=0)
        idx = np.floor((points - self.lo) / self.cell).astype(np.int64)
        self.dims = idx.max(axis=0) + 1
        keys = self._key(idx)
        self.order = np.argsort(keys, kind="stable")
        self.sorted_keys = keys[self.order]

    def _key(self, idx: np.ndarray) -> np.ndarray:
        return (idx[..., 0] * self.dims[1] + idx[..., 1]) * self.dims[2] + idx[..., 2]

    def query(self, centres: np.ndarray, radius: float, sort: bool = False):
        """All (centre, point) pairs with |point - centre| <= radius (radius <= cell).

        Returns:
            (cid int64 [K], pid int64 [K], d2 float64 [K] squared distances [m^2]). With
            ``sort=True`` pairs are ordered by centre, then point index; otherwise the order
            is deterministic but unspecified.
        """
        if radius > self.cell * (1.0 + 1e-12):
            raise ValueError("radius exceeds the grid cell size")
        centres = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
        n_c = len(centres)
        chunk = max(1, (1 << 16) // 27)
        out_c, out_p, out_d = [], [], []
        r2 = radius * radius
        for s in range(0, n_c, chunk):
            cen = centres[s : s + chunk]
            cidx = np.floor((cen - self.lo) / self.cell).astype(np.int64)
            nb = cidx[:, None, :] + self._OFFSETS[None, :, :]  # [c, 27, 3]
            valid = np.all((nb >= 0) & (nb < self.dims), axis=2)
            keys = self._key(nb)
            start = np.searchsorted(self.sorted_keys, keys, side="left")
            end = np.searchsorted(self.sorted_keys, keys, side="right")
            counts = np.where(valid, end - start, 0).ravel()
            total = int(counts.sum())
            if total == 0:
                continue
            owner = np.repeat(np.arange(s, s + len(cen), dtype=np.int64), counts.reshape(len(cen), 27).sum(axis=1))
            first = np.cumsum(counts) - counts
            pos = np.repeat(start.ravel() - first, counts) + np.arange(total, dtype=np.int64)
            pid = self.order[pos]
            diff = self.points[pid] - centres[owner]
            d2 = np.einsum("ij,ij->i", diff, diff)
            keep = np.flatnonzero(d2 <= r2)
            out_c.append(np.take(owner, keep))
            out_p.append(np.take(pid, keep))
            out_d.append(np.take(d2, keep))
        if not out_c:
            e = np.zeros(0, dtype=np.int64)
            return e, e.copy(), np.zeros(0)
        cid = np.concatenate(out_c)
        pid = np.concatenate(out_p)
        d2 = np.concatenate(out_d)
        if sort:
            o = np.argsort(cid * len(self.points) + pid, kind="stable")
            cid, pid, d2 = cid[o], pid[o], d2[o]
        return cid, pid, d2


def _sq_dist_matrix(points: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Exact squared distances float64 [n, C] (sum of squared coordinate differences)."""
    d2 = (points[:, 0:1] - centres[None, :, 0]) ** 2
    d2 += (points[:, 1:2] - centres[None, :, 1]) ** 2
    d2 += (points[:, 2:3] - centres[None, :, 2]) ** 2
    return d2


def _nearest_centre(points: np.ndarray, centres: np.ndarray, second: bool = False):
    """Nearest centre per point (first wins ties), by chunked brute force (O(N C) time).

    Returns:
        (index int64 [n], squared distance float64 [n]) and, with ``second=True``, also the
        squared distance to the second-nearest centre (inf when C == 1).
    """
    n, n_c = len(points), len(centres)
    best = np.empty(n, dtype=np.int64)
    best_d2 = np.empty(n, dtype=np.float64)
    second_d2 = np.full(n, np.inf) if second else None
    rows = max(1, _CHUNK_ELEMENTS // max(n_c, 1))
    for s in range(0, n, rows):
        d2 = _sq_dist_matrix(points[s : s + rows], centres)
        r = np.arange(len(d2))
        k = np.argmin(d2, axis=1)
        best[s : s + rows] = k
        best_d2[s : s + rows] = d2[r, k]
        if second and n_c > 1:
            d2[r, k] = np.inf
            second_d2[s : s + rows] = d2.min(axis=1)
    if second:
        return best, best_d2, second_d2
    return best, best_d2


# --------------------------------------------------------------------------------------------
# algorithms


def _kmeans(points: np.ndarray, masses: np.ndarray, n_clusters: int, rng: np.random.Generator):
    """k-means seeding (ALGORITHM.md 4.3) with deterministic reseeding of empty clusters.

    Lloyd's iteration (assign every particle to its nearest centre, move every centre to the
    mass-weighted mean of its particles, stop when no assignment changes), accelerated with
    Hamerly's distance bounds: a particle whose upper bound to its own centre is below the
    lower bound to every other centre cannot change its assignment and is not re-tested.
    The assignments are those of plain Lloyd's method.

    Returns:
        (centres float64 [n_clusters, 3] [m], Lloyd iterations).
    """
    n = len(points)
    seeds = rng.choice(n, size=n_clusters, replace=False)
    centres = points[seeds].copy()
    assign = np.full(n, -1, dtype=np.int64)
    upper = lower = None  # Hamerly bounds [m]; None forces a full assignment pass
    iterations = 0
    while iterations < MAX_KMEANS_ITERATIONS:
        iterations += 1
        if upper is None:
            new_assign, d2, d2b = _nearest_centre(points, centres, second=True)
            upper, lower = np.sqrt(d2), np.sqrt(d2b)
        else:
            new_assign = assign.copy()
            test = np.flatnonzero(upper * (1.0 + 1e-9) >= lower)
            if len(test):
                diff = points[test] - centres[assign[test]]
                upper[test] = np.sqrt(np.einsum("ij,ij->i", diff, diff))
                test = test[upper[test] * (1.0 + 1e-9) >= lower[test]]
            if len(test):
                k, d2, d2b = _nearest_centre(points[test], centres, second=True)
                new_assign[test] = k
                upper[test] = np.sqrt(d2)
                lower[test] = np.sqrt(d2b)
        mass = np.bincount(new_assign, weights=masses, minlength=n_clusters)
        empty = np.flatnonzero(mass <= 0.0)
        if len(empty):
            # Reseed each empty cluster at one of the particles farthest from their centre
            # (distinct particles, ties broken by particle index), then reassign everything.
            dist = points - centres[new_assign]
            far = np.argsort(-np.einsum("ij,ij->i", dist, dist), kind="stable")[: len(empty)]
            centres[empty] = points[far]
            assign = np.full(n, -1, dtype=np.int64)
            upper = lower = None
            continue
        if np.array_equal(new_assign, assign):
            break
        assign = new_assign
        old = centres.copy()
        for a in range(3):
            centres[:, a] = np.bincount(assign, weights=masses * points[:, a], minlength=n_clusters) / mass
        move = np.sqrt(np.einsum("ij,ij->i", centres - old, centres - old))
        upper += move[assign]
        lower -= move.max()
    return centres, iterations


def _fuzzy(points, masses, centres, h, grid, spec):
    """Weighted fuzzy iteration (ALGORITHM.md 4.5).

    Returns:
        (centres [C, 3], iterations, ok) -- ``ok`` is False when the attempt failed (no
        convergence, particles left uncovered, or stalled).
    """
    n, n_c = len(points), len(centres)
    prev_counts = np.full(n_c, -1, dtype=np.int64)
    tol = CONVERGENCE_TOL * h * h
    blackhole = float(spec.blackhole)
    iterations = 0
    converged = False
    stalled = 0
    # Verlet-style candidate lists: pairs within h (1 + skin) of reference centres stay valid
    # until some centre has moved more than skin * h from its reference position.
    ref = cand_c = cand_p = cand_x = None
    skin2 = (VERLET_SKIN * h) ** 2
    while (not converged or iterations < MIN_FUZZY_ITERATIONS) and iterations < spec.max_iterations:
        iterations += 1
        converged = True
        if ref is None or np.max(np.einsum("ij,ij->i", centres - ref, centres - ref)) > skin2:
            ref = centres.copy()
            cand_c, cand_p, _ = grid.query(ref, h * (1.0 + VERLET_SKIN))
            cand_x = [np.take(points[:, a], cand_p) for a in range(3)]  # SoA: fast 1-D gathers
        d2 = np.zeros(len(cand_c))
        for a in range(3):
            t = cand_x[a] - np.take(np.ascontiguousarray(centres[:, a]), cand_c)
            t *= t
            d2 += t
        sel = np.flatnonzero(d2 <= h * h)
        w = kernel_weights(np.take(d2, sel), h, spec.kernel, spec.kernel_weight)
        if spec.kernel in ("poly6", "blend"):  # poly6 is 0 on the sphere d = h
            pos = np.flatnonzero(w > 0.0)
            sel, w = np.take(sel, pos), np.take(w, pos)
        cid, pid = np.take(cand_c, sel), np.take(cand_p, sel)
        x = [np.take(cand_x[a], sel) for a in range(3)]
        counts = np.bincount(cid, minlength=n_c)
        counts_changed = not np.array_equal(counts, prev_counts)
        if counts_changed:
            converged = False
        prev_counts = counts
        total_w = np.bincount(pid, weights=w, minlength=n)
        uncovered = np.flatnonzero(total_w <= 0.0)
        share_mass = w / np.take(total_w, pid) * np.take(masses, pid)
        if len(uncovered):
            converged = False
            near, _ = _nearest_centre(points[uncovered], centres)
            cid = np.concatenate([cid, near])
            x = [np.concatenate([x[a], points[uncovered, a]]) for a in range(3)]
            share_mass = np.concatenate([share_mass, blackhole * masses[uncovered]])
        den = np.bincount(cid, weights=share_mass, minlength=n_c)
        new_centres = centres.copy()
        has = den > 0.0
        for a in range(3):
            num = np.bincount(cid, weights=share_mass * x[a], minlength=n_c)
            new_centres[has, a] = num[has] / den[has]
        move2 = np.einsum("ij,ij->i", new_centres - centres, new_centres - centres)
        moved = bool(np.any(move2 > tol))
        if moved:
            converged = False
        centres = new_centres
        if len(uncovered) and not moved and not counts_changed:
            stalled += 1
            if stalled >= STALL_PATIENCE:
                return centres, iterations, False
        else:
            stalled = 0
    return centres, iterations, converged


def _random_centres(points, h, grid, spec, rng):
    """Random clustering (ALGORITHM.md 4.2): seed clusters at random uncovered particles."""
    covered = np.zeros(len(points), dtype=bool)
    seeds = []
    while True:
        free = np.flatnonzero(~covered)
        if len(free) == 0:
            break
        seed = int(free[rng.integers(len(free))])
        seeds.append(seed)
        _, pid, d2 = grid.query(points[seed : seed + 1], h)
        w = kernel_weights(d2, h, spec.kernel, spec.kernel_weight)
        covered[pid[w > 0.0]] = True
        covered[seed] = True
    return points[np.asarray(seeds, dtype=np.int64)].copy()


def _memberships(grid, centres, h, kernel, kernel_weight, n):
    """Final range query -> (ClusterSet without empty clusters, kept centres, all covered?)."""
    cid, pid, d2 = grid.query(centres, h, sort=True)
    w = kernel_weights(d2, h, kernel, kernel_weight)
    pos = w > 0.0
    cid, pid, w = cid[pos], pid[pos], w[pos]
    counts = np.bincount(cid, minlength=len(centres))
    keep = counts > 0
    offsets = np.zeros(int(keep.sum()) + 1, dtype=np.int64)
    np.cumsum(counts[keep], out=offsets[1:])
    cs = ClusterSet(offsets=offsets, particles=pid.astype(np.int64), weights=w.astype(np.float64))
    covered = np.zeros(n, dtype=bool)
    covered[pid] = True
    return cs, centres[keep], bool(covered.all())


def _check_inputs(positions, masses):
    positions = np.ascontiguousarray(positions, dtype=np.float64)
    masses = np.ascontiguousarray(masses, dtype=np.float64)
    if positions.ndim != 2 or positions.shape[1] != 3:
        raise ValueError(f"positions must have shape [N, 3], got {positions.shape}")
    if len(positions) == 0:
        raise ValueError("cannot cluster an empty body")
    if masses.shape != (len(positions),):
        raise ValueError(f"masses must have shape [{len(positions)}], got {masses.shape}")
    if not np.all(np.isfinite(positions)):
        raise ValueError("positions must be finite")
    if not np.all(np.isfinite(masses) & (masses > 0.0)):
        raise ValueError("masses must be finite and > 0")
    return positions, masses


def cluster_particles(positions: np.ndarray, masses: np.ndarray, spec: ClusteringSpec) -> ClusterSet:
    """Cluster one body (ALGORITHM.md section 4, with the retry loop of 4.6).

    Args:
        positions: float64 [N, 3] rest positions [m].
        masses: float64 [N] particle masses [kg] (> 0).
        spec: clustering parameters (algorithm, kernel, n_clusters, radius h, limits, seed).

    Returns:
        ClusterSet: offsets int64 [C+1], particles int64 (ascending within each cluster),
        raw kernel weights float64 > 0, and the radius h [m] of the attempt that made them.
        Every particle is in at least one cluster.

    Raises:
        ClusteringError: no attempt covered every particle within the retry limits.
        ValueError: bad inputs or an unknown algorithm/kernel.
    """
    return cluster_particles_with_info(positions, masses, spec)[0]


def cluster_particles_with_info(
    positions: np.ndarray, masses: np.ndarray, spec: ClusteringSpec
) -> tuple[ClusterSet, ClusteringInfo]:
    """`cluster_particles`, also returning a `ClusteringInfo` (centres, iterations, attempts)."""
    positions, masses = _check_inputs(positions, masses)
    if spec.algorithm not in ALGORITHMS:
        raise ValueError(f"unknown clustering algorithm {spec.algorithm!r}; expected one of {', '.join(ALGORITHMS)}")
    if spec.kernel not in KERNELS:
        raise ValueError(_kernel_message(spec.kernel))
    n = len(positions)
    n_clusters = int(spec.n_clusters)
    h = float(spec.neighbor_radius)
    if n_clusters < 1:
        raise ValueError(f"n_clusters must be >= 1, got {n_clusters}")
    if not (h > 0.0 and math.isfinite(h)):
        raise ValueError(f"neighbor_radius must be finite and > 0, got {h}")
    n_max = n if spec.n_clusters_max is None else min(int(spec.n_clusters_max), n)
    h_max = math.inf if spec.neighbor_radius_max is None else float(spec.neighbor_radius_max)
    if n_clusters > n and spec.algorithm != "random":
        warnings.warn(
            f"n_clusters={n_clusters} exceeds the particle count {n}; clamped to {n}", UserWarning, stacklevel=2
        )
    n_clusters = min(n_clusters, n_max)
    h = min(h, h_max)

    for attempt in range(1, MAX_ATTEMPTS + 1):
        rng = np.random.default_rng(spec.seed)
        grid = _CellGrid(positions, h * (1.0 + VERLET_SKIN))
        if spec.algorithm == "random":
            centres = _random_centres(positions, h, grid, spec, rng)
            iterations, ok = len(centres), True
        else:
            centres, iterations = _kmeans(positions, masses, n_clusters, rng)
            ok = True
            if spec.algorithm == "fuzzy":
                centres, iterations, ok = _fuzzy(positions, masses, centres, h, grid, spec)
        if ok:
            cs, kept, covered = _memberships(grid, centres, h, spec.kernel, spec.kernel_weight, n)
            if covered:
                cs.neighbor_radius = float(h)
                info = ClusteringInfo(kept, iterations, attempt, n_clusters, h)
                return cs, info
        # Retry with more clusters and a larger radius (section 4.6).
        if n_clusters >= n_max and h >= h_max:
            raise ClusteringError(
                f"clustering failed with n_clusters={n_clusters} and neighbor_radius={h:g} m, "
                "both at their maxima; raise n_clusters_max / neighbor_radius_max"
            )
        n_clusters = min(int(math.ceil(RETRY_GROWTH * n_clusters)), n_max)
        h = min(RETRY_GROWTH * h, h_max)
    raise ClusteringError(
        f"clustering failed after {MAX_ATTEMPTS} attempts (last n_clusters={n_clusters}, "
        f"neighbor_radius={h:g} m); check the scene scale and neighbor_radius"
    )


# --------------------------------------------------------------------------------------------
# fast lattice path for large bodies


def grid_clusters(
    positions: np.ndarray,
    masses: np.ndarray,
    cell_size: float,
    radius: float,
    kernel: str = "invsq",
    kernel_weight: float = 2.0,
    min_members: int = 4,
    chunk: int = 1 << 18,
) -> ClusterSet:
    """Lattice clustering for large bodies: one cluster per occupied lattice cell.

    The bounding box is tiled with cubic cells of edge `cell_size` starting at its minimum
    corner; every cell containing a particle becomes a cluster centred at the cell centre,
    and particle i joins cluster c iff ``|x_i - c| <= radius`` and its kernel weight is > 0.
    With ``radius > sqrt(3)/2 * cell_size`` every particle is covered by its own cell's
    cluster. Clusters with fewer than `min_members` members are dropped unless that would
    leave one of their particles uncovered (tiny clusters have a rank-deficient A_qq).
    Clusters are ordered by cell (x-major), members ascending. Cost O(N K) with K the number
    of lattice cells within `radius` of a particle's cell (27 for ``radius <= 1.5 cell_size``).

    Args:
        positions: float64 [N, 3] rest positions [m].
        masses: float64 [N] [kg] (validated only; the lattice ignores mass).
        cell_size: lattice spacing [m]; N / (occupied cells) is the particles per cluster.
        radius: membership radius [m].
        kernel: ``invsq``, ``box``, ``poly6`` or ``blend`` (radius plays the role of h).
        kernel_weight: blend constant beta.
        min_members: see above (0 or 1 keeps every non-empty cluster).
        chunk: particles processed per batch (bounds temporary memory).

    Returns:
        ClusterSet (offsets int64 [C+1], particles int64, weights float64 > 0).

    Raises:
        ClusteringError: some particle is within `radius` of no cell centre.
    """
    positions, masses = _check_inputs(positions, masses)
    if kernel not in KERNELS:
        raise ValueError(_kernel_message(kernel))
    cell_size = float(cell_size)
    radius = float(radius)
    if not (cell_size > 0.0 and radius > 0.0 and math.isfinite(cell_size) and math.isfinite(radius)):
        raise ValueError("cell_size and radius must be finite and > 0")
    n = len(positions)
    lo = positions.min(axis=0)
    # Cell coordinates shifted by +1 so that every neighbour of an occupied cell has
    # non-negative coordinates inside a padded box of dims = extent + 2 (no aliasing).
    idx = np.floor((positions - lo) / cell_size).astype(np.int64) + 1
    dims = idx.max(axis=0) + 2
    keys = (idx[:, 0] * dims[1] + idx[:, 1]) * dims[2] + idx[:, 2]
    cells = np.unique(keys)  # sorted occupied cell keys; cluster id = rank
    n_c = len(cells)
    cz = cells % dims[2]
    cy = (cells // dims[2]) % dims[1]
    cx = cells // (dims[2] * dims[1])
    centre_cols = [lo[a] + (c.astype(np.float64) - 0.5) * cell_size for a, c in enumerate((cx, cy, cz))]
    n_keys = int(np.prod(dims))
    dense = n_keys <= max(4 * n, 1 << 22)
    if dense:  # direct lookup table cell key -> cluster id (-1: empty cell)
        table = np.full(n_keys, -1, dtype=np.int64)
        table[cells] = np.arange(n_c, dtype=np.int64)

    kmax = int(math.floor(radius / cell_size + 0.5))
    span = np.arange(-kmax, kmax + 1)
    offs = np.stack(np.meshgrid(span, span, span, indexing="ij"), axis=-1).reshape(-1, 3)
    gap = np.maximum(np.abs(offs) - 0.5, 0.0) * cell_size  # smallest possible axis distance
    offs = offs[np.einsum("ij,ij->i", gap, gap) <= radius * radius]
    off_keys = (offs[:, 0] * dims[1] + offs[:, 1]) * dims[2] + offs[:, 2]

    r2 = radius * radius
    out_c, out_p, out_w = [], [], []
    for s in range(0, n, chunk):
        kc = keys[s : s + chunk]
        lo_i = idx[s : s + chunk]
        pcols = [np.ascontiguousarray(positions[s : s + chunk, a]) for a in range(3)]
        for o, ok in zip(offs, off_keys):
            if kmax > 1:  # neighbours may leave the padded box: check coordinates
                nb = lo_i + o
                inb = np.flatnonzero(np.all((nb >= 0) & (nb < dims), axis=1))
                k = np.take(kc, inb) + ok
            else:
                inb = None
                k = kc + ok
            if dense:
                slot = np.take(table, k)
                hit = np.flatnonzero(slot >= 0)
            else:
                slot = np.minimum(np.searchsorted(cells, k), n_c - 1)
                hit = np.flatnonzero(np.take(cells, slot) == k)
            slot = np.take(slot, hit)
            rows = hit if inb is None else np.take(inb, hit)
            d2 = np.zeros(len(rows))
            for a in range(3):
                t = np.take(pcols[a], rows) - np.take(centre_cols[a], slot)
                t *= t
                d2 += t
            near = np.flatnonzero(d2 <= r2)
            w = kernel_weights(np.take(d2, near), radius, kernel, kernel_weight)
            good = np.flatnonzero(w > 0.0)
            out_c.append(np.take(np.take(slot, near), good))
            out_p.append(np.take(np.take(rows, near), good) + s)
            out_w.append(np.take(w, good))
    cid = np.concatenate(out_c)
    pid = np.concatenate(out_p)
    w = np.concatenate(out_w)
    del out_c, out_p, out_w

    covered = np.bincount(pid, minlength=n) > 0
    if not covered.all():
        raise ClusteringError(
            f"{int((~covered).sum())} particles are within radius={radius:g} m of no cell centre; "
            f"use radius > {math.sqrt(3.0) / 2.0:.3f} * cell_size"
        )
    counts = np.bincount(cid, minlength=n_c)
    if min_members > 1:
        small = counts < min_members
        if small.any():
            from_big = ~small[cid]
            big_cover = np.bincount(pid[from_big], minlength=n) > 0
            needed = np.zeros(n_c, dtype=bool)
            needed[cid[small[cid] & ~big_cover[pid]]] = True
            drop = small & ~needed
            if drop.any():
                keep = ~drop[cid]
                cid, pid, w = cid[keep], pid[keep], w[keep]
                remap = np.cumsum(~drop) - 1
                cid = remap[cid]
                n_c = int((~drop).sum())
                counts = np.bincount(cid, minlength=n_c)
    order = np.argsort(cid * n + pid)  # unique keys: cluster-major, particles ascending
    offsets = np.zeros(n_c + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    return ClusterSet(offsets=offsets, particles=pid[order], weights=w[order])


# --------------------------------------------------------------------------------------------
# statistics


def cluster_statistics(cs: ClusterSet, n_particles: int) -> dict:
    """Summary numbers of a clustering.

    Args:
        cs: the clusters.
        n_particles: N, the body's particle count.

    Returns:
        dict with ``clusters`` (C), ``memberships`` (total), ``mean_members``,
        ``min_members``, ``max_members`` (per cluster), ``mean_clusters_per_particle``
        (memberships / N), ``min_clusters_per_particle``, ``max_clusters_per_particle``,
        ``uncovered`` (particles in no cluster) and ``coverage`` (fraction covered, 0..1).
    """
    counts = np.diff(np.asarray(cs.offsets, dtype=np.int64))
    per_particle = np.bincount(np.asarray(cs.particles, dtype=np.int64), minlength=n_particles)[:n_particles]
    covered = int(np.count_nonzero(per_particle))
    has_c = len(counts) > 0
    has_p = n_particles > 0
    return {
        "clusters": int(len(counts)),
        "memberships": int(counts.sum()),
        "mean_members": float(counts.mean()) if has_c else 0.0,
        "min_members": int(counts.min()) if has_c else 0,
        "max_members": int(counts.max()) if has_c else 0,
        "mean_clusters_per_particle": float(per_particle.mean()) if has_p else 0.0,
        "min_clusters_per_particle": int(per_particle.min()) if has_p else 0,
        "max_clusters_per_particle": int(per_particle.max()) if has_p else 0,
        "uncovered": int(n_particles - covered),
        "coverage": float(covered / n_particles) if has_p else 1.0,
    }
