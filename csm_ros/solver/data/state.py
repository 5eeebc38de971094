"""State: everything that changes during a run and must survive a restart or a device switch."""

from __future__ import annotations

import numpy as np
import warp as wp

from csm_ros.solver.data.model import copy_prefix, copy_rows
from csm_ros.solver.topology.topology_arrays import TopologyArrays

#: particle_flags bit: the particle is kinematic (driven by a grip, skips shape matching).
FLAG_KINEMATIC = 1

#: Per-particle state arrays and their types (``vec3``, ``mat33``, ``real``: of the model's precision).
PARTICLE_FIELDS = {"particle_q": "vec3", "particle_qd": "vec3", "particle_flags": int, "particle_fragment": int,
                   "particle_lineage": int}
#: Per-cluster state arrays and their types.
CLUSTER_FIELDS = {"cluster_fp": "mat33", "cluster_hardening": "real", "cluster_toughness_scale": "real",
                  "cluster_fracture_clock": "real", "cluster_just_fractured": int, "cluster_piece": int,
                  "piece_fragment": int, "cluster_split_pending": "real", "cluster_sibling": int,
                  "cluster_proxy_centre": "vec3", "cluster_proxy_planes": "proxy_planes",
                  "cluster_proxy_plane_count": int}


def field_dtype(model, kind):
    """The Warp dtype of a state field of type `kind` in the model's precision."""
    return getattr(model.precision, kind) if isinstance(kind, str) else kind


class State:
    """Dynamic arrays (capacity-sized; the first `particle_count` / `cluster_count` rows are live).

    Attributes:
        topology: the particle-cluster topology on the device (`TopologyArrays`; fracture edits it).
        particle_q: vec3 [N] positions [m] (vec3d in float64 precision, like every real field).
        particle_qd: vec3 [N] velocities [m/s].
        particle_flags: int [N] bit flags (`FLAG_KINEMATIC`).
        particle_fragment: int [N] stable id of the connected piece the particle belongs to.
        particle_lineage: int [N] the index at upload of the particle a particle was cloned
            from (its own index for an original; the reference's particle id, which its
            self-collision reads: `kernels/reference_collision.py`).
        cluster_fp: mat33 [C] plastic deformation F^p (identity at rest).
        cluster_hardening: float [C] accumulated plastic strain (hardening variable).
        cluster_toughness_scale: float [C] toughness multiplier (10 for clusters straddling a grip plane, else 1).
        cluster_fracture_clock: float [C] time since the cluster last split [s] (inf: never).
        cluster_just_fractured: int [C] 1 while a split cluster waits for its stretch to relax.
        cluster_piece: int [C] root cluster of the cluster's piece at the last fragment labelling.
        piece_fragment: int [C] fragment id of the piece rooted at each cluster index (read at
            root indices only; `kernels/pieces.py`).
        cluster_split_pending: float [C] profile reference_2016, within a step's fracture
            stage: the excess [1] of a candidate whose split waits for a conflicting one of
            the same step to be done (its next round), else 0.
        sim_time: float [1] device copy of the simulated time, advanced inside the step [s].
        time: simulated time [s]; step: steps taken; next_fragment_id: next unused fragment id.
        toughness_key: the (control, version) whose grips `cluster_toughness_scale` was computed
            for (None: not yet); the solver recomputes it only for other grips.
    """

    def __init__(self, model, device: str | None = None):
        device = device or model.device
        self.device = device
        for name, kind in PARTICLE_FIELDS.items():
            setattr(self, name, wp.zeros(model.particle_capacity, dtype=field_dtype(model, kind), device=device))
        for name, kind in CLUSTER_FIELDS.items():
            setattr(self, name, wp.zeros(model.cluster_capacity, dtype=field_dtype(model, kind), device=device))
        self.sim_time = wp.zeros(1, dtype=model.precision.real, device=device)
        self.precision = model.precision
        self.topology = TopologyArrays(model)
        self.time = 0.0
        self.step = 0
        self.next_fragment_id = 1
        self.toughness_key = None

    @classmethod
    def from_host(cls, model, host: dict[str, np.ndarray], topology, time: float = 0.0, step: int = 0,
                  next_fragment_id: int = 1) -> "State":
        """Build a state on `model.device` from host arrays holding the live rows and the host
        `Topology` they belong to."""
        s = cls(model)
        s.topology.upload(topology)
        s.load_host(model, host)
        s.time, s.step, s.next_fragment_id = time, step, next_fragment_id
        s.sim_time.fill_(time)
        return s

    def load_host(self, model, host: dict[str, np.ndarray]) -> None:
        """Replace the live rows by `host` arrays, reallocating when the model's capacity changed."""
        for name, kind in list(PARTICLE_FIELDS.items()) + list(CLUSTER_FIELDS.items()):
            cap = model.particle_capacity if name in PARTICLE_FIELDS else model.cluster_capacity
            if getattr(self, name).shape[0] != cap:
                setattr(self, name, wp.zeros(cap, dtype=field_dtype(model, kind), device=self.device))
            copy_rows(getattr(self, name), np.asarray(host[name]))

    def rows_struct(self):
        """The rows that travel with particles and clusters through a topology change, as one
        kernel argument (`kernels.topology_change.Rows`)."""
        r = self.precision.kernels("topology_change").Rows()
        r.q, r.qd, r.flags, r.fragment = self.particle_q, self.particle_qd, self.particle_flags, self.particle_fragment
        r.fp, r.hardening, r.toughness_scale = self.cluster_fp, self.cluster_hardening, self.cluster_toughness_scale
        r.clock, r.just_fractured, r.piece = self.cluster_fracture_clock, self.cluster_just_fractured, self.cluster_piece
        r.pending = self.cluster_split_pending
        r.lineage, r.sibling = self.particle_lineage, self.cluster_sibling
        r.proxy_centre, r.proxy_planes = self.cluster_proxy_centre, self.cluster_proxy_planes
        r.proxy_plane_count = self.cluster_proxy_plane_count
        # (the fracture stage points these at the solver's uncommitted plastic state)
        r.fp_new, r.hardening_new = self.cluster_fp, self.cluster_hardening
        return r

    def to_host(self) -> dict[str, np.ndarray]:
        """Host copies of the live rows of every array (not the topology: `topology.host()`)."""
        out = {}
        for name in PARTICLE_FIELDS:
            out[name] = getattr(self, name).numpy()[: self.particle_count].copy()
        for name in CLUSTER_FIELDS:
            out[name] = getattr(self, name).numpy()[: self.cluster_count].copy()
        return out

    def reallocate(self, model, capacities) -> None:
        """Grow every buffer to `capacities` (set on `model`), keeping the contents (outside the
        captured step): each array copied whole on the device, in stream order behind the steps
        in flight, so nothing waits for them (rows past the live counts are dead either way)."""
        model.particle_capacity, model.cluster_capacity, model.membership_capacity = capacities
        self.topology.reallocate(capacities)
        for name, kind in list(PARTICLE_FIELDS.items()) + list(CLUSTER_FIELDS.items()):
            old = getattr(self, name)
            new = wp.zeros(model.particle_capacity if name in PARTICLE_FIELDS else model.cluster_capacity,
                           dtype=field_dtype(model, kind), device=self.device)
            copy_prefix(new, old)
            setattr(self, name, new)

    def copy_pairs(self, other: "State") -> list:
        """(this state's array, `other`'s) for every device array of the state and its
        topology - `other` a state of the same device, precision and capacities: the
        device-to-device copies (`model.copy_prefix`) that make this state a copy of `other`'s
        (the host fields and live counts are not copied: the caller keeps those). A checkpoint
        (`step/checkpoint.py`) is taken this way."""
        return ([(getattr(self, name), getattr(other, name))
                 for name in list(PARTICLE_FIELDS) + list(CLUSTER_FIELDS) + ["sim_time"]]
                + self.topology.copy_pairs(other.topology))

    @property
    def particle_count(self) -> int:
        return self.topology.particle_count

    @property
    def cluster_count(self) -> int:
        return self.topology.cluster_count


def initial_host_state(topology, positions: np.ndarray, velocities: np.ndarray,
                       toughness_scale: np.ndarray | float = 1.0) -> dict:
    """Host arrays (float64 where real) of a fresh state of the host `Topology`: F^p = I, no
    hardening, never fractured, pieces labelled (`fragments.initial_pieces`)."""
    from csm_ros.solver.topology.fragments import initial_pieces

    from csm_ros.solver.kernels.reference_collision import MAX_PROXY_PLANES
    from csm_ros.solver.topology.topology import member_columns, weighted_means

    N, C = topology.particle_count, topology.cluster_count
    fragment, cluster_piece, piece_fragment, _ = initial_pieces(topology)
    rest_com = weighted_means(member_columns(topology.rest_positions, topology.member_particle),
                              np.asarray(topology.member_mass, np.float64), topology.cluster_offsets)
    return {
        "particle_q": np.asarray(positions, np.float64).reshape(N, 3),
        "particle_qd": np.asarray(velocities, np.float64).reshape(N, 3),
        "particle_flags": np.zeros(N, np.int32),
        "particle_fragment": fragment,
        "cluster_fp": np.tile(np.eye(3), (C, 1, 1)),
        "cluster_hardening": np.zeros(C),
        "cluster_toughness_scale": np.broadcast_to(np.asarray(toughness_scale, np.float64), (C,)).copy(),
        "cluster_fracture_clock": np.full(C, np.inf),
        "cluster_just_fractured": np.zeros(C, np.int32),
        "cluster_piece": cluster_piece,
        "piece_fragment": piece_fragment,
        "cluster_split_pending": np.zeros(C),
        "particle_lineage": np.arange(N, dtype=np.int32),
        "cluster_sibling": np.full(C, -1, np.int32),
        "cluster_proxy_centre": rest_com.reshape(C, 3),
        "cluster_proxy_planes": np.zeros((C, MAX_PROXY_PLANES, 4)),
        "cluster_proxy_plane_count": np.zeros(C, np.int32),
    }
