"""TopologyArrays: the particle-cluster topology on the device, part of the `State`.

Uploaded once from a host `Topology`; from then on fracture edits the arrays in place, inside
the step (`fracture.FractureStage`), and the host copy is downloaded only when asked for
(`host`). The arrays are capacity-sized (`Model` capacities); the kernels of a step launch over
the capacities and skip the rows past the live counts, which they read from the device array
`active` (`kernels/active.py`), so a captured step survives every topology change that fits
the buffers. The host's live counts mirror `active`, copied after each step. The geometry is in
the model's precision (`precision.Precision`: float32 unless ``solver.precision`` says float64);
"float", "vec3" and "mat33" below are of that precision.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from csm_ros.solver.data.model import copy_prefix, copy_rows
from csm_ros.solver.kernels.active import ACTIVE_SLOTS
from csm_ros.solver.kernels.reductions import launch_per_cluster
from csm_ros.solver.topology.topology import Topology


class TopologyArrays:
    """The device topology of one state.

    Particle arrays (capacity N, live `particle_count`):
        particle_mass: float [N] mass m_i [kg] (the sum of the particle's effective masses).
        particle_offsets: int [N + 1] particle -> membership CSR offsets.
        rest_positions: vec3 [N] rest positions r_i [m].
        particle_radius: float [N] collision radius [m] (that of the particle's body).
        particle_body: int [N] body index.
    Membership arrays (capacity K, live `membership_count`), cluster order:
        member_particle, member_cluster: int [K] particle and cluster index.
        member_mass: float [K] effective mass mu_ic = (w_ic/W_i) m_i [kg].
        member_share: float [K] w_ic / W_i.
        member_rest_offset: vec3 [K] rest offset q_ic [m].
        particle_members: int [K] membership indices grouped by particle (ascending cluster).
    Cluster arrays (capacity C, live `cluster_count`):
        cluster_offsets: int [C + 1] cluster -> membership CSR offsets.
        cluster_mass: float [C] M_c [kg]; cluster_mass64: float64 [C] M_c as the float64 sum of
            the stored effective masses [kg].
        cluster_mq: vec3d [C] sum_i mu_ic q_ic [kg m] (zero up to round-off).
        cluster_aqq_inv: mat33 [C] pseudo-inverse of A_qq [1/(kg m^2)].
        cluster_width: float [C] rest radius h_c [m].
        cluster_rank: int [C] rank of A_qq (3 for a solid cluster; halves below 2 are culled).
        cluster_derived: int [C] 1 when the cluster's rest data (shares aside) were last computed
            on the device from its current memberships (`topology_change.rederive_clusters`),
            0 after an upload: a topology change computes them again only for clusters whose
            memberships changed and for those not derived yet (the values are the same).
        cluster_body: int [C] body index (a cluster never spans bodies).
    Live counts:
        active: int [3] particles, clusters, memberships on the device; `particle_count`,
            `cluster_count`, `membership_count` mirror them on the host (waiting, on a GPU,
            for the last step's copy).
    """

    def __init__(self, model, topology: Topology | None = None):
        self.device = model.device
        self.precision = model.precision
        self._body_radius = np.asarray(model.body_radius, np.float64)
        self._pending = None
        self._stale = False
        self._allocate(model.capacities)
        if topology is not None:
            self.upload(topology)

    # -- allocation ---------------------------------------------------------------------------
    def _allocate(self, capacities) -> None:
        d, real, vec3 = self.device, self.precision.real, self.precision.vec3
        N, C, K = self.capacities = tuple(int(c) for c in capacities)
        self.particle_mass = wp.zeros(N, dtype=real, device=d)
        self.particle_offsets = wp.zeros(N + 1, dtype=int, device=d)
        self.rest_positions = wp.zeros(N, dtype=vec3, device=d)
        self.particle_radius = wp.zeros(N, dtype=real, device=d)
        self.particle_body = wp.zeros(N, dtype=int, device=d)
        self.cluster_body = wp.zeros(C, dtype=int, device=d)
        self.member_particle = wp.zeros(K, dtype=int, device=d)
        self.member_cluster = wp.zeros(K, dtype=int, device=d)
        self.member_mass = wp.zeros(K, dtype=real, device=d)
        self.member_share = wp.zeros(K, dtype=real, device=d)
        self.member_rest_offset = wp.zeros(K, dtype=vec3, device=d)
        self.particle_members = wp.zeros(K, dtype=int, device=d)
        self.cluster_offsets = wp.zeros(C + 1, dtype=int, device=d)
        self.cluster_mass = wp.zeros(C, dtype=real, device=d)
        self.cluster_mass64 = wp.zeros(C, dtype=wp.float64, device=d)
        self.cluster_mq = wp.zeros(C, dtype=wp.vec3d, device=d)
        self.cluster_aqq_inv = wp.zeros(C, dtype=self.precision.mat33, device=d)
        self.cluster_width = wp.zeros(C, dtype=real, device=d)
        self.cluster_rank = wp.zeros(C, dtype=int, device=d)
        self.cluster_derived = wp.zeros(C, dtype=int, device=d)
        self.active = wp.zeros(ACTIVE_SLOTS, dtype=int, device=d)
        Members = self.precision.kernels("topology_change").Members
        members = Members()
        for name in Members.vars:
            setattr(members, name, getattr(self, name))
        self._struct = members

    def struct(self):
        """The arrays as one kernel argument (`kernels.topology_change.Members`)."""
        return self._struct

    def fits(self, topology: Topology) -> bool:
        N, C, K = self.capacities
        return topology.particle_count <= N and topology.cluster_count <= C and topology.membership_count <= K

    def reallocate(self, capacities) -> None:
        """New buffers of `capacities` (at least the current ones) holding the current topology
        (outside the captured step): each array copied whole on the device, in stream order
        behind the steps in flight, so nothing waits for them and the host needs no count."""
        old = {name: getattr(self, name) for name in self._array_names()}
        self._allocate(capacities)
        for name, arr in old.items():
            copy_prefix(getattr(self, name), arr)

    def copy_pairs(self, other: "TopologyArrays") -> list:
        """(this one's array, `other`'s) for every device array (same device, precision and
        capacities): what a copy of `other` into this one copies (`State.copy_pairs`); the
        host's live counts are not copied (a checkpoint sets them from its copy of `active`
        when it is read, `adopt_device_counts`)."""
        return [(getattr(self, name), getattr(other, name)) for name in self._array_names()]

    def adopt_device_counts(self) -> None:
        """Read the live counts from `active` (a host read: waits for the copies into it) and mark
        the host topology stale, so `host` downloads the arrays."""
        self._pending = None
        self.set_counts(self.active.numpy(), True)

    def _array_names(self) -> list[str]:
        return [k for k, v in vars(self).items() if isinstance(v, wp.array)]

    # -- upload / download --------------------------------------------------------------------
    def upload(self, topology: Topology) -> None:
        """Copy a (derived) topology into the device arrays; it must fit the capacities."""
        if not self.fits(topology):
            raise ValueError("topology exceeds the buffer capacity; reallocate first")
        t = topology
        radius = self._body_radius
        self._host, self._stale, self._pending = t, False, None
        self._counts = (t.particle_count, t.cluster_count, t.membership_count)
        real = self.precision.np_real
        # the solver's particle mass is the sum of its memberships' stored effective masses, so
        # that m_i (w_ic / W_i) = mu_ic holds exactly for the stored values (momentum balance)
        mu = t.member_mass.astype(real)
        m_eff = np.bincount(t.member_particle, weights=mu.astype(np.float64), minlength=t.particle_count)
        covered = np.bincount(t.member_particle, minlength=t.particle_count) > 0
        copy_rows(self.particle_mass, np.where(covered, m_eff, t.masses).astype(real))
        copy_rows(self.particle_offsets, t.particle_offsets.astype(np.int32))
        copy_rows(self.rest_positions, t.rest_positions.astype(real))
        body = np.asarray(t.particle_body, np.int64)
        if len(radius) and len(body):
            copy_rows(self.particle_radius, radius[body].astype(real))
        copy_rows(self.particle_body, body.astype(np.int32))
        first = t.member_particle[t.cluster_offsets[:-1][np.diff(t.cluster_offsets) > 0]]
        cluster_body = np.zeros(t.cluster_count, np.int64)
        cluster_body[np.diff(t.cluster_offsets) > 0] = body[first]
        copy_rows(self.cluster_body, cluster_body.astype(np.int32))
        copy_rows(self.member_particle, t.member_particle.astype(np.int32))
        copy_rows(self.member_cluster, t.member_cluster.astype(np.int32))
        copy_rows(self.member_mass, mu)
        copy_rows(self.member_share, t.member_share.astype(real))
        copy_rows(self.member_rest_offset, t.member_rest_offset.astype(real))
        copy_rows(self.particle_members, t.particle_members.astype(np.int32))
        copy_rows(self.cluster_offsets, t.cluster_offsets.astype(np.int32))
        copy_rows(self.cluster_mass, t.cluster_mass.astype(real))
        copy_rows(self.cluster_aqq_inv, t.cluster_aqq_inv.astype(real))
        copy_rows(self.cluster_width, t.cluster_width.astype(real))
        copy_rows(self.cluster_rank, t.cluster_rank.astype(np.int32))
        copy_rows(self.cluster_derived, np.zeros(t.cluster_count, np.int32))  # (host-derived)
        copy_rows(self.active, np.array([t.particle_count, t.cluster_count, t.membership_count], np.int32))
        if t.cluster_count:
            launch_per_cluster(self.precision.kernels("shape_matching").cluster_rest_sums, t.cluster_count, device=self.device,
                               inputs=[self.cluster_offsets, self.member_mass, self.member_rest_offset],
                               outputs=[self.cluster_mass64, self.cluster_mq])

    def host(self) -> Topology:
        """The host (NumPy) copy of the live topology, downloaded again after the device edited
        it (the memberships' weights are their shares w_ic / W_i; rest offsets as stored)."""
        N, C, K = self._live()
        if self._stale:
            self._stale = False
            self._host = Topology(
                rest_positions=self.rest_positions.numpy()[:N].astype(np.float64),
                masses=self.particle_mass.numpy()[:N].astype(np.float64),
                particle_body=self.particle_body.numpy()[:N].astype(np.int32),
                cluster_offsets=self.cluster_offsets.numpy()[:C + 1].astype(np.int64),
                member_particle=self.member_particle.numpy()[:K].astype(np.int64),
                member_weight=self.member_share.numpy()[:K].astype(np.float64),
                member_rest_offset=self.member_rest_offset.numpy()[:K].astype(np.float64),
            ).derive(recentre=False)
        return self._host

    def lonely_count(self) -> int:
        """Live particles in no cluster (only a scene can have them; the first step's rebuild
        removes them)."""
        N = self.particle_count
        return int(np.count_nonzero(np.diff(self.particle_offsets.numpy()[:N + 1]) == 0))

    # -- live counts --------------------------------------------------------------------------
    def mark_pending(self, source) -> None:
        """The device counts changed in a step whose copies `source.resolve()` waits for."""
        self._pending = source

    def set_counts(self, active: np.ndarray, changed: bool) -> None:
        """Adopt the device's live counts (host copy of `active`); `changed`: the topology was edited."""
        self._counts = tuple(int(v) for v in active[:3])
        self._stale = self._stale or bool(changed)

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
