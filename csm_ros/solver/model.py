"""Model: the static, per-topology device arrays of a scene.

A `Model` is uploaded from a host `Topology` (the ground truth of memberships); fracture
edits the topology on the host and calls `Model.upload` again. Arrays are allocated with
head-room (`capacity`) so a topology change rarely reallocates; the kernels of a step launch
over the capacities and skip the rows past the live counts, which they read from the device
array `active` (`kernels/active.py`), so a captured step survives a topology change that
fits the buffers. All geometry is float32 on the device.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import warp as wp

from .kernels.reductions import launch_per_cluster
from .kernels.shape_matching import cluster_rest_sums
from .topology import Topology, topology_from_bodies

#: Initial head-room of the particle / cluster / membership buffers over the scene's counts.
CAPACITY_HEADROOM = 1.5
#: Buffers never grow beyond this multiple of the scene's initial counts (fracture then stops).
CAPACITY_CAP = 8.0


def resolve_device(name: str) -> str:
    """Map ``auto`` / ``cpu`` / ``cuda`` / ``cuda:N`` to an available Warp device name."""
    wp.init()
    cuda_count = wp.get_cuda_device_count()
    if name == "auto":
        return "cuda:0" if cuda_count > 0 else "cpu"
    if name == "cpu":
        return "cpu"
    if name == "cuda" or name.startswith("cuda:"):
        index = 0 if name == "cuda" else int(name[5:])
        if index >= cuda_count:
            raise ValueError(f"device '{name}' is not available ({cuda_count} CUDA device(s) present)")
        return f"cuda:{index}"
    raise ValueError(f"unknown device '{name}' (use auto, cpu, cuda or cuda:N)")


class Model:
    """Static arrays of one topology on one device.

    Particle arrays (capacity `particle_capacity`, active `particle_count`):
        particle_mass: float [N] mass m_i [kg] (= sum of the particle's stored effective masses).
        particle_offsets: int [N + 1] particle -> membership CSR offsets.
        rest_positions: vec3 [N] rest positions r_i [m].
    Membership arrays (capacity `membership_capacity`, active `membership_count`), cluster order:
        member_particle: int [K] particle index.
        member_cluster: int [K] cluster index.
        member_mass: float [K] effective mass mu_ic = (w_ic/W_i) m_i [kg].
        member_share: float [K] w_ic / W_i.
        member_rest_offset: vec3 [K] rest offset q_ic [m].
        particle_members: int [K] membership indices grouped by particle.
    Cluster arrays (capacity `cluster_capacity`, active `cluster_count`):
        cluster_offsets: int [C + 1] cluster -> membership CSR offsets.
        cluster_mass: float [C] M_c [kg].
        cluster_mass64: float64 [C] M_c as the float64 sum of the stored float32 effective masses [kg].
        cluster_mq: vec3d [C] sum_i mu_ic q_ic [kg m] (zero up to round-off); these two are summed on
            the device at upload (`kernels.shape_matching.cluster_rest_sums`), not per step.
        cluster_aqq_inv: mat33 [C] pseudo-inverse of A_qq [1/(kg m^2)].
        cluster_width: float [C] rest radius h_c [m].
    Collision radii:
        particle_radius: float [N] collision radius [m] (that of the particle's body).
        body_radius: host float64 [B] collision radius of every body [m]; max_particle_radius [m].
    Bodies:
        particle_body: int [N], cluster_body: int [C] body index (a cluster never spans bodies).
        body_material: host list [B] of each body's own ``material.*`` / ``fracture.*`` overrides.
    Live counts:
        active: int [2] the live particle and cluster counts on the device (`kernels/active.py`).
    Planes and every other interaction live in `Control` (they are addressable at runtime).
    """

    def __init__(self, topology: Topology, device: str, body_radius=None,
                 capacity: tuple[int, int, int] | None = None, body_material=None):
        self.device = device
        self.topology = topology
        bodies = int(np.max(topology.particle_body)) + 1 if topology.particle_count else 1
        self.body_radius = (np.zeros(bodies) if body_radius is None else
                            np.asarray(body_radius, np.float64).reshape(-1))
        self.max_particle_radius = float(self.body_radius.max()) if len(self.body_radius) else 0.0
        self.body_material = list(body_material) if body_material is not None else [{} for _ in range(bodies)]
        if capacity is None:
            capacity = tuple(max(16, int(math.ceil(CAPACITY_HEADROOM * n))) for n in
                             (topology.particle_count, topology.cluster_count, topology.membership_count))
        self.initial_counts = (topology.particle_count, topology.cluster_count, topology.membership_count)
        self.capacity_cap = CAPACITY_CAP
        self.particle_capacity, self.cluster_capacity, self.membership_capacity = capacity
        self._allocate()
        self.upload(topology)

    # -- allocation ---------------------------------------------------------------------------
    def _allocate(self) -> None:
        d, N, C, K = self.device, self.particle_capacity, self.cluster_capacity, self.membership_capacity
        self.particle_mass = wp.zeros(N, dtype=float, device=d)
        self.particle_offsets = wp.zeros(N + 1, dtype=int, device=d)
        self.rest_positions = wp.zeros(N, dtype=wp.vec3, device=d)
        self.particle_radius = wp.zeros(N, dtype=float, device=d)
        self.particle_body = wp.zeros(N, dtype=int, device=d)
        self.cluster_body = wp.zeros(C, dtype=int, device=d)
        self.member_particle = wp.zeros(K, dtype=int, device=d)
        self.member_cluster = wp.zeros(K, dtype=int, device=d)
        self.member_mass = wp.zeros(K, dtype=float, device=d)
        self.member_share = wp.zeros(K, dtype=float, device=d)
        self.member_rest_offset = wp.zeros(K, dtype=wp.vec3, device=d)
        self.particle_members = wp.zeros(K, dtype=int, device=d)
        self.cluster_offsets = wp.zeros(C + 1, dtype=int, device=d)
        self.cluster_mass = wp.zeros(C, dtype=float, device=d)
        self.cluster_mass64 = wp.zeros(C, dtype=wp.float64, device=d)
        self.cluster_mq = wp.zeros(C, dtype=wp.vec3d, device=d)
        self.cluster_aqq_inv = wp.zeros(C, dtype=wp.mat33, device=d)
        self.cluster_width = wp.zeros(C, dtype=float, device=d)
        self.active = wp.zeros(2, dtype=int, device=d)

    @property
    def capacities(self) -> tuple[int, int, int]:
        """(particle, cluster, membership) buffer capacities; they change only on reallocation."""
        return self.particle_capacity, self.cluster_capacity, self.membership_capacity

    def fits(self, topology: Topology) -> bool:
        return (topology.particle_count <= self.particle_capacity
                and topology.cluster_count <= self.cluster_capacity
                and topology.membership_count <= self.membership_capacity)

    def grow_to_fit(self, topology: Topology) -> bool:
        """Reallocate (doubling) so `topology` fits, within `CAPACITY_CAP`. Returns False if it cannot."""
        caps = list(self.capacities)
        need = [topology.particle_count, topology.cluster_count, topology.membership_count]
        limit = [max(16, int(CAPACITY_CAP * n)) for n in self.initial_counts]
        for i in range(3):
            while caps[i] < need[i]:
                caps[i] *= 2
            if caps[i] > limit[i]:
                if need[i] > limit[i]:
                    return False
                caps[i] = limit[i]
        if tuple(caps) != self.capacities:
            self.particle_capacity, self.cluster_capacity, self.membership_capacity = caps
            self._allocate()
        return True

    # -- upload -------------------------------------------------------------------------------
    def upload(self, topology: Topology) -> None:
        """Copy a (derived) topology into the device arrays; it must fit the capacities."""
        if not self.fits(topology):
            raise ValueError("topology exceeds the model capacity; call grow_to_fit first")
        t = topology
        self.topology = t
        self.particle_count, self.cluster_count, self.membership_count = (
            t.particle_count, t.cluster_count, t.membership_count)
        # the solver's particle mass is the sum of its memberships' float32 effective masses, so
        # that m_i (w_ic / W_i) = mu_ic holds exactly for the stored values (momentum balance)
        mu32 = t.member_mass.astype(np.float32)
        m_eff = np.bincount(t.member_particle, weights=mu32.astype(np.float64), minlength=t.particle_count)
        covered = np.bincount(t.member_particle, minlength=t.particle_count) > 0
        copy_rows(self.particle_mass, np.where(covered, m_eff, t.masses).astype(np.float32))
        copy_rows(self.particle_offsets, t.particle_offsets.astype(np.int32))
        copy_rows(self.rest_positions, t.rest_positions.astype(np.float32))
        body = np.asarray(t.particle_body, np.int64)
        copy_rows(self.particle_radius, self.body_radius[body].astype(np.float32))
        copy_rows(self.particle_body, body.astype(np.int32))
        first = t.member_particle[t.cluster_offsets[:-1][np.diff(t.cluster_offsets) > 0]]
        cluster_body = np.zeros(t.cluster_count, np.int64)
        cluster_body[np.diff(t.cluster_offsets) > 0] = body[first]
        copy_rows(self.cluster_body, cluster_body.astype(np.int32))
        copy_rows(self.member_particle, t.member_particle.astype(np.int32))
        copy_rows(self.member_cluster, t.member_cluster.astype(np.int32))
        copy_rows(self.member_mass, t.member_mass.astype(np.float32))
        copy_rows(self.member_share, t.member_share.astype(np.float32))
        copy_rows(self.member_rest_offset, t.member_rest_offset.astype(np.float32))
        copy_rows(self.particle_members, t.particle_members.astype(np.int32))
        copy_rows(self.cluster_offsets, t.cluster_offsets.astype(np.int32))
        copy_rows(self.cluster_mass, t.cluster_mass.astype(np.float32))
        copy_rows(self.cluster_aqq_inv, t.cluster_aqq_inv.astype(np.float32))
        copy_rows(self.cluster_width, t.cluster_width.astype(np.float32))
        copy_rows(self.active, np.array([t.particle_count, t.cluster_count], np.int32))
        if t.cluster_count:
            launch_per_cluster(cluster_rest_sums, t.cluster_count, device=self.device,
                               inputs=[self.cluster_offsets, self.member_mass, self.member_rest_offset],
                               outputs=[self.cluster_mass64, self.cluster_mq])

    def to_device(self, device: str) -> "Model":
        """The same model (topology, radii, capacities) on another device."""
        m = Model(self.topology, device, self.body_radius, self.capacities, self.body_material)
        m.initial_counts, m.capacity_cap = self.initial_counts, self.capacity_cap
        return m


def copy_rows(dst: wp.array, src: np.ndarray) -> None:
    """Copy the host array `src` into the leading rows of `dst` (same dtype layout). A CPU
    array is written through its NumPy view; for a GPU the host array is wrapped, not copied,
    on its way."""
    n = len(src)
    if n == 0:
        return
    if dst.device.is_cpu:
        dst.numpy()[:n] = src
        return
    wp.copy(dst, wp.array(np.ascontiguousarray(src), dtype=dst.dtype, device="cpu", copy=False), count=n)


def cluster_bodies(scene) -> Topology:
    """Cluster every body of a `SceneSpec` on its own (or take its explicit clusters)."""
    bodies = []
    for body in scene.bodies:
        clusters = body.clusters
        if clusters is None:
            from .clustering import cluster_particles

            clusters = cluster_particles(np.asarray(body.positions, np.float64), np.asarray(body.masses, np.float64),
                                         body.clustering)
        bodies.append((body.positions, body.masses, clusters))
    topo = topology_from_bodies(bodies)
    bad = np.flatnonzero(topo.cluster_rank < 2)
    if len(bad):
        warnings.warn(f"{len(bad)} cluster(s) with a rank < 2 rest shape (collinear or coincident members) "
                      "are kept but cannot resist deformation", stacklevel=2)
    return topo
