"""Model: the device arrays of a scene's particle-cluster topology.

A `Model` is uploaded once from a host `Topology`; from then on fracture edits the device
arrays in place, inside the step (`fracture.FractureStage`), and the host `topology` is
downloaded again only when someone asks for it. Arrays are allocated with head-room
(`capacity`) so a topology change rarely reallocates; the kernels of a step launch over the
capacities and skip the rows past the live counts, which they read from the device array
`active` (`kernels/active.py`), so a captured step survives every topology change that fits
the buffers. The host's live counts are a mirror of `active`, copied after each step. All
geometry is float32 on the device.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import warp as wp

from .kernels.active import ACTIVE_SLOTS
from .kernels.reductions import launch_per_cluster
from .kernels.shape_matching import cluster_rest_sums
from .kernels.topology_change import Members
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
        cluster_rank: int [C] rank of A_qq (3 for a solid cluster; culled below 2).
    Collision radii:
        particle_radius: float [N] collision radius [m] (that of the particle's body).
        body_radius: host float64 [B] collision radius of every body [m]; max_particle_radius [m].
    Bodies:
        particle_body: int [N], cluster_body: int [C] body index (a cluster never spans bodies).
        body_material: host list [B] of each body's own ``material.*`` / ``fracture.*`` overrides.
    Live counts:
        active: int [3] the live particle, cluster and membership counts on the device
            (`kernels/active.py`); `particle_count`, `cluster_count`, `membership_count` mirror
            them on the host (waiting, on a GPU, for the last step's copy).
        total_mass: the scene's mass at upload [kg] (the scale of the culling threshold).
    Planes and every other interaction live in `Control` (they are addressable at runtime).
    """

    def __init__(self, topology: Topology, device: str, body_radius=None,
                 capacity: tuple[int, int, int] | None = None, body_material=None):
        self.device = device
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
        self._pending = None
        self._topology_stale = False
        self.total_mass = float(np.sum(topology.masses))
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
        self.cluster_rank = wp.zeros(C, dtype=int, device=d)
        self.active = wp.zeros(ACTIVE_SLOTS, dtype=int, device=d)
        members = Members()
        for name in Members.vars:
            setattr(members, name, getattr(self, name))
        self._members = members

    def members_struct(self) -> Members:
        """The topology arrays as one kernel argument (`kernels.topology_change.Members`)."""
        return self._members

    @property
    def capacities(self) -> tuple[int, int, int]:
        """(particle, cluster, membership) buffer capacities; they change only on reallocation."""
        return self.particle_capacity, self.cluster_capacity, self.membership_capacity

    def fits(self, topology: Topology) -> bool:
        return (topology.particle_count <= self.particle_capacity
                and topology.cluster_count <= self.cluster_capacity
                and topology.membership_count <= self.membership_capacity)

    def grown_capacities(self, need) -> tuple[int, int, int] | None:
        """Capacities (doubling) that hold `need` = (particles, clusters, memberships), within
        `capacity_cap` times the initial counts; None if the cap cannot hold them."""
        caps = list(self.capacities)
        limit = [max(16, int(self.capacity_cap * n)) for n in self.initial_counts]
        for i in range(3):
            if need[i] > limit[i]:
                return None
            while caps[i] < need[i]:
                caps[i] *= 2
            caps[i] = min(caps[i], max(limit[i], self.capacities[i]))
        return tuple(caps)

    def reallocate(self, capacities: tuple[int, int, int]) -> None:
        """New buffers of `capacities` holding the current topology (outside the captured step)."""
        topo = self.topology
        self.particle_capacity, self.cluster_capacity, self.membership_capacity = capacities
        self._allocate()
        self.upload(topo)

    # -- live counts and the host topology -------------------------------------------------------
    def mark_counts_pending(self, source) -> None:
        """The device counts changed in a step whose copies `source.resolve()` waits for."""
        self._pending = source

    def set_counts(self, active: np.ndarray) -> None:
        self._counts = tuple(int(v) for v in active[:3])

    def topology_changed(self) -> None:
        """The device topology was edited; `topology` downloads it again when asked."""
        self._topology_stale = True

    def _live(self) -> tuple[int, int, int]:
        if self._pending is not None:
            source, self._pending = self._pending, None
            source.resolve()
        return self._counts

    @property
    def particle_count(self) -> int:
        return self._live()[0]

    @property
    def cluster_count(self) -> int:
        return self._live()[1]

    @property
    def membership_count(self) -> int:
        return self._live()[2]

    @property
    def topology(self) -> Topology:
        """The host (NumPy) copy of the live topology, downloaded when the device edited it."""
        self._live()
        if self._topology_stale:
            self._topology = self.download()
            self._topology_stale = False
        return self._topology

    def download(self) -> Topology:
        """The live device topology as a derived host `Topology` (the memberships' weights are
        their shares w_ic / W_i; rest offsets as stored)."""
        N, C, K = self._live()
        return Topology(
            rest_positions=self.rest_positions.numpy()[:N].astype(np.float64),
            masses=self.particle_mass.numpy()[:N].astype(np.float64),
            particle_body=self.particle_body.numpy()[:N].astype(np.int32),
            cluster_offsets=self.cluster_offsets.numpy()[:C + 1].astype(np.int64),
            member_particle=self.member_particle.numpy()[:K].astype(np.int64),
            member_weight=self.member_share.numpy()[:K].astype(np.float64),
            member_rest_offset=self.member_rest_offset.numpy()[:K].astype(np.float64),
        ).derive(recentre=False)

    # -- upload -------------------------------------------------------------------------------
    def upload(self, topology: Topology) -> None:
        """Copy a (derived) topology into the device arrays; it must fit the capacities."""
        if not self.fits(topology):
            raise ValueError("topology exceeds the model capacity; call reallocate first")
        t = topology
        self._topology, self._topology_stale, self._pending = t, False, None
        self._counts = (t.particle_count, t.cluster_count, t.membership_count)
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
        copy_rows(self.cluster_rank, t.cluster_rank.astype(np.int32))
        copy_rows(self.active, np.array([t.particle_count, t.cluster_count, t.membership_count], np.int32))
        if t.cluster_count:
            launch_per_cluster(cluster_rest_sums, t.cluster_count, device=self.device,
                               inputs=[self.cluster_offsets, self.member_mass, self.member_rest_offset],
                               outputs=[self.cluster_mass64, self.cluster_mq])

    def to_device(self, device: str) -> "Model":
        """The same model (topology, radii, capacities) on another device."""
        m = Model(self.topology, device, self.body_radius, self.capacities, self.body_material)
        m.initial_counts, m.capacity_cap, m.total_mass = self.initial_counts, self.capacity_cap, self.total_mass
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
