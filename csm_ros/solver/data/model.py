"""Model: what stays fixed for the life of a scene's buffers.

The device, the buffer capacities (with head-room over the scene's counts, grown only by a
reallocation), each body's collision radius and material overrides, the scene's mass. The
particle-cluster topology changes with fracture and belongs to the `State`
(`topology_arrays.TopologyArrays`).
"""

from __future__ import annotations

import copy
import math
import warnings

import numpy as np
import warp as wp

from csm_ros.solver.data.precision import numpy_scalar, precision_of
from csm_ros.solver.topology.topology import Topology, topology_from_bodies

#: Initial head-room of the particle / cluster / membership buffers over the scene's counts.
CAPACITY_HEADROOM = 1.5
#: On the CPU the cluster buffers start at the cap (`CAPACITY_CAP`): a CPU pass covers the live
#: rows only, so unused clusters cost nothing but a little memory (a few hundred bytes each),
#: while each growth of them costs a capture of the step (about 30 ms, and about 20 ms more
#: per extra host thread): fracture scenes grew their clusters one to four times.
CPU_CLUSTER_HEADROOM = 8.0
#: On the CPU the particle buffers start at three times the scene's particles: a growth costs a
#: capture of the step (25 ms on one thread, 44-64 ms on 2-16: the one step of the fracturing
#: ball and the twisting bar above 16.7 ms on 4 cores), and the fracture scenes peak at
#: 1.09-1.92 times their particles (outlier clones and fragment duplicates: broken_heart 1.09,
#: the plates 1.27-1.30, fracturing_ball 1.61, twisting_bar_fracture 1.92), which at 3x stays
#: below `step.solver.GROW_AT` (2.25x). A CPU pass covers the live rows only, so the room costs
#: little but memory (280-580 B a particle of capacity measured on the bundled scenes).
CPU_PARTICLE_HEADROOM = 3.0
#: Buffers never grow beyond this multiple of the scene's initial counts (fracture then stops).
CAPACITY_CAP = 8.0
#: On a GPU, a scene that can fracture starts with at least this many spare particles and
#: clusters (beyond `CAPACITY_HEADROOM`): each growth costs a capture of the step (5-13 ms on
#: the H200, the largest steps there), and the small fracture scenes outgrew 1.5x: the
#: fracturing ball's clusters peak at 7.1x its 30 (three growths), the twisting bar's particles
#: at 1.9x its 5 317. A spare row costs a GPU kernel launched over the capacity only the early
#: return of its threads; a large scene keeps the proportional head-room (1M particles: 1.5M).
GPU_SPARE_PARTICLES = 16384
GPU_SPARE_CLUSTERS = 512


def initial_capacities(counts, cpu: bool, fracture: bool) -> tuple[int, int, int]:
    """(particle, cluster, membership) buffer rows for a scene of `counts` (particles,
    clusters, memberships) on the CPU (`cpu`) or a GPU, where `fracture` says whether any body
    can fracture (clones and split clusters add rows; memberships stay at most the scene's)."""
    n, c, m = (int(x) for x in counts)
    if cpu:
        rows = (CPU_PARTICLE_HEADROOM * n, CPU_CLUSTER_HEADROOM * c, CAPACITY_HEADROOM * m)
    elif fracture:
        rows = (max(CAPACITY_HEADROOM * n, n + GPU_SPARE_PARTICLES), max(CAPACITY_HEADROOM * c, c + GPU_SPARE_CLUSTERS),
                CAPACITY_HEADROOM * m)
    else:
        rows = (CAPACITY_HEADROOM * n, CAPACITY_HEADROOM * c, CAPACITY_HEADROOM * m)
    return tuple(max(16, int(math.ceil(r))) for r in rows)


#: Upper estimate of the memory one particle of a scene takes on its device [bytes]: the
#: arrays of state, topology and solver measured 280-580 B per particle on the bundled scenes
#: (with the initial head-room), times about four for buffer growth under fracture, the two
#: device checkpoints (`step/checkpoint.py`: 400-490 B per particle together, measured on
#: broken_heart and bar) and the contact grid.
BYTES_PER_PARTICLE = 2048
#: Fraction of a device's available memory a scene may plan to use.
MEMORY_FRACTION = 0.8


class SceneTooLarge(ValueError):
    """A scene needs more memory than its device has (`check_memory`)."""


def available_memory(device: str) -> int | None:
    """Bytes the device can still give [B]: a CUDA device's free memory, the host's
    MemAvailable for ``cpu`` (None where it cannot be read)."""
    d = wp.get_device(device)
    if d.is_cuda:
        return int(d.free_memory)
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        import os
        return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def check_memory(particle_count: int, device: str) -> None:
    """Refuse (`SceneTooLarge`, before anything is clustered or allocated) a scene of
    `particle_count` particles whose estimated memory (`BYTES_PER_PARTICLE`) exceeds
    `MEMORY_FRACTION` of what `device` has available."""
    need = int(particle_count) * BYTES_PER_PARTICLE
    have = available_memory(device)
    if have is not None and need > MEMORY_FRACTION * have:
        fit = int(MEMORY_FRACTION * have / BYTES_PER_PARTICLE)
        raise SceneTooLarge(f"a scene of {particle_count} particles needs about {need / 1e9:.1f} GB on {device}, "
                            f"which has {have / 1e9:.1f} GB available (about {fit} particles fit)")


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
    """The static description of a scene on one device.

    Attributes:
        device: Warp device name.
        precision: the `Precision` of the arrays and kernels (``solver.precision``).
        particle_capacity, cluster_capacity, membership_capacity: buffer rows (`capacities`).
        initial_counts: (particles, clusters, memberships) of the scene as loaded.
        capacity_cap: buffers never grow beyond this multiple of the initial counts.
        total_mass: the scene's mass [kg] (the scale of the culling threshold).
        body_radius: host float64 [B] collision radius of every body [m]; max_particle_radius [m].
        body_material: host list [B] of each body's own ``material.*`` / ``fracture.*`` overrides.
        body_cluster_radius: host float64 [B] clustering radius h of every body [m] (the proxy
            sphere radius of the reference_2016 self-collision; 0 when not known).
        cluster_collision_blend: beta of the reference_2016 self-collision [1] (the reference
            scenes' collisionRestitution, 0.5).
    `fracture` (construction only): whether a body can fracture, for the initial head-room
    (`initial_capacities`); `capacity` overrides it.
    Planes and every other interaction live in `Control` (they are addressable at runtime).
    """

    def __init__(self, topology: Topology, device: str, body_radius=None,
                 capacity: tuple[int, int, int] | None = None, body_material=None, body_cluster_radius=None,
                 cluster_collision_blend: float = 0.5, precision: str = "float32", fracture: bool = False):
        self.device = device
        self.precision = precision_of(precision)
        bodies = int(np.max(topology.particle_body)) + 1 if topology.particle_count else 1
        self.body_radius = (np.zeros(bodies) if body_radius is None else
                            np.asarray(body_radius, np.float64).reshape(-1))
        self.max_particle_radius = float(self.body_radius.max()) if len(self.body_radius) else 0.0
        self.body_material = list(body_material) if body_material is not None else [{} for _ in range(bodies)]
        self.body_cluster_radius = (np.zeros(bodies) if body_cluster_radius is None else
                                    np.asarray(body_cluster_radius, np.float64).reshape(-1))
        self.cluster_collision_blend = float(cluster_collision_blend)
        self.initial_counts = (topology.particle_count, topology.cluster_count, topology.membership_count)
        if capacity is None:
            capacity = initial_capacities(self.initial_counts, wp.get_device(device).is_cpu, fracture)
        self.capacity_cap = CAPACITY_CAP
        self.particle_capacity, self.cluster_capacity, self.membership_capacity = capacity
        self.total_mass = float(np.sum(topology.masses))

    @property
    def capacities(self) -> tuple[int, int, int]:
        """(particle, cluster, membership) buffer capacities; they change only on reallocation."""
        return self.particle_capacity, self.cluster_capacity, self.membership_capacity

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

    def to_device(self, device: str, precision: str | None = None) -> "Model":
        """The same description (radii, materials, capacities, cap) on another device (and in
        another precision)."""
        m = copy.copy(self)
        m.device = device
        if precision is not None:
            m.precision = precision_of(precision)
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
    host = np.ascontiguousarray(src, dtype=numpy_scalar(dst.dtype))
    wp.copy(dst, wp.array(host, dtype=dst.dtype, device="cpu", copy=False), count=n)


def copy_prefix(dst: wp.array, src: wp.array) -> None:
    """Copy the leading ``min(len(dst), len(src))`` rows of the device array `src` into `dst`
    (same device and dtype): one copy in stream order on a GPU, nothing waits for it."""
    wp.copy(dst, src, count=min(dst.shape[0], src.shape[0]))


def cluster_bodies(scene, seed: int = 0) -> tuple[Topology, list[float]]:
    """Cluster every body of a `SceneSpec` on its own (or take its explicit clusters); `seed`
    (``solver.seed``) is added to each body's own clustering seed, so 0 keeps the scene's
    clustering and another value draws another one. Returns the topology and every body's
    clustering radius [m]: that of the attempt that made its clusters (a retried clustering
    ends with a larger one), the spec's where the clusters do not say."""
    bodies, radii = [], []
    for body in scene.bodies:
        clusters = body.clusters
        if clusters is None:
            from dataclasses import replace

            from csm_ros.solver.topology.clustering import cluster_particles

            spec = replace(body.clustering, seed=int(body.clustering.seed) + int(seed)) if seed else body.clustering
            clusters = cluster_particles(np.asarray(body.positions, np.float64), np.asarray(body.masses, np.float64),
                                         spec)
        bodies.append((body.positions, body.masses, clusters))
        radius = clusters.neighbor_radius
        radii.append(float(body.clustering.neighbor_radius if radius is None else radius))
    topo = topology_from_bodies(bodies)
    bad = np.flatnonzero(topo.cluster_rank < 2)
    if len(bad):
        warnings.warn(f"{len(bad)} cluster(s) with a rank < 2 rest shape (collinear or coincident members) "
                      "are kept but cannot resist deformation", stacklevel=2)
    return topo, radii
