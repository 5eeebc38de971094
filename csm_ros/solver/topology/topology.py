"""Host-side (NumPy) particle-cluster topology: the membership CSR in both directions.

`Topology` says which particle belongs to which cluster with what weight and rest offset. A
scene's topology is built here and uploaded once to the state's device arrays
(`topology_arrays.TopologyArrays`), which fracture then edits on the device; `host()` downloads
a `Topology` again on demand. All arrays are NumPy; float64 for geometry.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Singular values of A_qq below this fraction of the largest are treated as zero in the
#: pseudo-inverse (ALGORITHM.md decision 6) ...
PINV_RELATIVE_TOL = 1e-6
#: ... and so are those of a spread below this RMS rest offset [m] (a 1-member cluster's offset
#: is round-off, ~1e-17 m, whose inverse would overflow float32).
PINV_ABSOLUTE_SPREAD = 1e-6


@dataclass
class Topology:
    """Particles, clusters and their memberships.

    Primary arrays (edited by fracture):
        rest_positions: float64 [N, 3] rest positions r_i [m].
        masses: float64 [N] particle masses m_i [kg].
        particle_body: int32 [N] index of the body a particle belongs to.
        cluster_offsets: int64 [C + 1] CSR offsets, cluster -> memberships.
        member_particle: int64 [K] particle of each membership (cluster order).
        member_weight: float64 [K] raw kernel weight w_ic.
        member_rest_offset: float64 [K, 3] rest offset q_ic = r_i - rbar_c [m].

    Derived arrays (`derive()` recomputes them):
        member_cluster: int64 [K] cluster of each membership.
        particle_total_weight: float64 [N] W_i = sum_c w_ic (0 for particles in no cluster).
        member_mass: float64 [K] effective mass mu_ic = (w_ic / W_i) m_i [kg].
        member_share: float64 [K] w_ic / W_i.
        cluster_mass: float64 [C] M_c [kg].
        cluster_rest_com: float64 [C, 3] rest centre of mass [m].
        cluster_aqq_inv: float64 [C, 3, 3] pseudo-inverse of A_qq [1/(kg m^2)].
        cluster_width: float64 [C] rest radius h_c = max |q_ic| [m].
        cluster_rank: int64 [C] rank of A_qq (3 for a proper solid cluster).
        particle_offsets: int64 [N + 1] CSR offsets, particle -> memberships.
        particle_members: int64 [K] membership indices (into the cluster-order arrays),
            grouped by particle, ascending cluster within a particle.
    """

    rest_positions: np.ndarray
    masses: np.ndarray
    particle_body: np.ndarray
    cluster_offsets: np.ndarray
    member_particle: np.ndarray
    member_weight: np.ndarray
    member_rest_offset: np.ndarray | None = None

    @property
    def particle_count(self) -> int:
        return int(len(self.masses))

    @property
    def cluster_count(self) -> int:
        return int(len(self.cluster_offsets) - 1)

    @property
    def membership_count(self) -> int:
        return int(len(self.member_particle))

    def derive(self, recentre: bool = True) -> "Topology":
        """Recompute every derived array from the primary ones (vectorised). Returns self.

        With `recentre`, rest offsets are recomputed as q_ic = r_i - rbar_c with the
        effective-mass-weighted rest centre rbar_c (the 2016 reference, ALGORITHM.md §5).
        """
        N, C = self.particle_count, self.cluster_count
        counts = np.diff(self.cluster_offsets)
        self.member_cluster = np.repeat(np.arange(C, dtype=np.int64), counts)
        W = np.bincount(self.member_particle, weights=self.member_weight, minlength=N).astype(np.float64)
        self.particle_total_weight = W
        # (np.take: the same gathers as fancy indexing, several times faster on [K, 3] arrays)
        Wm = W.take(self.member_particle)
        share = self.member_weight / np.where(Wm > 0, Wm, 1.0)
        self.member_share = share
        mu = share * np.asarray(self.masses, np.float64).take(self.member_particle)
        self.member_mass = mu
        # members are stored cluster by cluster: per-cluster sums and maxima reduce contiguous slices
        M = segment_sums(mu, self.cluster_offsets)
        self.cluster_mass = M
        # (geometry as contiguous x, y, z columns [3, K]: faster gathers and sums, the same values)
        rc = member_columns(self.rest_positions, self.member_particle)
        rbar = weighted_means(rc, mu, self.cluster_offsets, M)
        self.cluster_rest_com = rbar
        if recentre or self.member_rest_offset is None:
            qc = rc - np.repeat(rbar.T, counts, axis=1)
            self.member_rest_offset = np.ascontiguousarray(qc.T)
        else:
            qc = np.ascontiguousarray(np.asarray(self.member_rest_offset, np.float64).T)
        self.cluster_width = segment_sums(column_norms(qc), self.cluster_offsets, np.maximum)
        self.cluster_aqq_inv, self.cluster_rank = pseudo_inverse_sym(cluster_aqq(mu, qc, self.cluster_offsets),
                                                                     self.cluster_mass)
        order = stable_argsort(self.member_particle, N)  # then by cluster: members are in cluster order
        self.particle_members = order.astype(np.int64)
        pcounts = np.bincount(self.member_particle, minlength=N)
        self.particle_offsets = np.concatenate([[0], np.cumsum(pcounts)]).astype(np.int64)
        return self

    def cluster_members(self, c: int) -> np.ndarray:
        """Particle indices of cluster `c`."""
        return self.member_particle[self.cluster_offsets[c]:self.cluster_offsets[c + 1]]


#: (row, column) of the lower triangle of a 3x3 matrix.
_LOWER = tuple((i, j) for i in range(3) for j in range(i + 1))


def segment_sums(values: np.ndarray, offsets: np.ndarray, op=np.add) -> np.ndarray:
    """`op`-reduction of values [K] over the CSR slices offsets [C + 1] -> [C] (0 for an empty slice).

    NumPy's ``reduceat`` over the non-empty slices: about ten times faster than a weighted
    ``bincount`` (pairwise sums within a slice, where bincount adds in order).
    """
    values = np.asarray(values, np.float64)
    offsets = np.asarray(offsets)
    out = np.zeros(len(offsets) - 1)
    filled = np.flatnonzero(offsets[1:] > offsets[:-1])
    if len(filled):
        out[filled] = op.reduceat(values, offsets[:-1][filled])
    return out


def member_columns(points: np.ndarray, member_particle: np.ndarray) -> np.ndarray:
    """points [N, 3] gathered per membership as contiguous columns: float64 [3, K]."""
    cols = np.ascontiguousarray(np.asarray(points, np.float64).reshape(-1, 3).T)
    return cols.take(np.asarray(member_particle), axis=1)


def weighted_means(cols: np.ndarray, weight: np.ndarray, offsets: np.ndarray, total: np.ndarray | None = None
                   ) -> np.ndarray:
    """Weighted mean over the CSR slices offsets [C + 1] of points given as columns cols [3, K]
    (`member_columns`) -> [C, 3] (0 where the slice's weight is 0); `total`: the per-slice
    weight sums, when already known."""
    if total is None:
        total = segment_sums(weight, offsets)
    s = np.stack([segment_sums(weight * cols[k], offsets) for k in range(3)], axis=1)
    return s / np.where(total > 0, total, 1.0)[:, None]


def cluster_aqq(mu: np.ndarray, qc: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """A_qq = sum mu q q^T [kg m^2] per CSR slice -> float64 [C, 3, 3], from the members' masses
    mu [K] [kg] and rest offsets as columns qc [3, K] [m] (symmetric; the lower triangle is
    what `pseudo_inverse_sym` reads)."""
    aqq = np.zeros((len(offsets) - 1, 3, 3))
    for i, j in _LOWER:
        aqq[:, i, j] = aqq[:, j, i] = segment_sums((mu * qc[i]) * qc[j], offsets)
    return aqq


def stable_argsort(keys: np.ndarray, bound: int) -> np.ndarray:
    """``np.argsort(keys, kind="stable")`` for integer keys in [0, bound): on 16-bit keys when they
    fit, where NumPy sorts by radix (an order of magnitude faster, the same permutation)."""
    keys = np.asarray(keys)
    if bound <= 1 << 16:
        keys = keys.astype(np.uint16)
    return np.argsort(keys, kind="stable")


def column_norms(cols: np.ndarray) -> np.ndarray:
    """Euclidean norms of the vectors given as x, y, z columns cols [3, K] -> float64 [K]
    (the same values as ``np.linalg.norm(cols.T, axis=1)``, several times faster; pass ``a.T``
    for vectors as rows a [K, 3])."""
    c = np.asarray(cols, np.float64)
    return np.sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2])


def pseudo_inverse_sym(a: np.ndarray, mass: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Pseudo-inverse of a batch of symmetric PSD 3x3 matrices A_qq and their ranks.

    Eigenvalues below `PINV_RELATIVE_TOL` times the largest, or below
    mass * `PINV_ABSOLUTE_SPREAD`^2 when the cluster masses are given, get a 0 (not 1e12) inverse.
    a: float64 [C, 3, 3] [kg m^2]; mass: float64 [C] [kg]. Returns (float64 [C, 3, 3], int64 [C]).
    """
    if len(a) == 0:
        return np.zeros((0, 3, 3)), np.zeros(0, dtype=np.int64)
    w, v = np.linalg.eigh(a)
    wmax = np.max(np.abs(w), axis=1, keepdims=True)
    keep = np.abs(w) > PINV_RELATIVE_TOL * np.where(wmax > 0, wmax, 1.0)
    keep &= wmax > 0
    if mass is not None:
        keep &= np.abs(w) > (np.asarray(mass, np.float64) * PINV_ABSOLUTE_SPREAD ** 2)[:, None]
    inv = np.where(keep, 1.0 / np.where(keep, w, 1.0), 0.0)
    return np.einsum("cij,cj,ckj->cik", v, inv, v), keep.sum(axis=1).astype(np.int64)


def topology_from_bodies(bodies) -> Topology:
    """Concatenate per-body particles and `ClusterSet`s into one `Topology` (derived)."""
    pos, mass, body_idx, offsets, parts, weights = [], [], [], [np.zeros(1, np.int64)], [], []
    p_base, k_base = 0, 0
    for b_i, (positions, masses, clusters) in enumerate(bodies):
        n = len(positions)
        pos.append(np.asarray(positions, np.float64).reshape(n, 3))
        mass.append(np.asarray(masses, np.float64).reshape(n))
        body_idx.append(np.full(n, b_i, np.int32))
        offsets.append(np.asarray(clusters.offsets[1:], np.int64) + k_base)
        parts.append(np.asarray(clusters.particles, np.int64) + p_base)
        weights.append(np.asarray(clusters.weights, np.float64))
        p_base += n
        k_base += len(clusters.particles)
    return Topology(
        rest_positions=np.concatenate(pos) if pos else np.zeros((0, 3)),
        masses=np.concatenate(mass) if mass else np.zeros(0),
        particle_body=np.concatenate(body_idx) if body_idx else np.zeros(0, np.int32),
        cluster_offsets=np.concatenate(offsets),
        member_particle=np.concatenate(parts) if parts else np.zeros(0, np.int64),
        member_weight=np.concatenate(weights) if weights else np.zeros(0),
    ).derive()
