"""Plain data describing a scene before it is turned into a solver model.

Every loader (YAML scene files, the reference JSON format, procedural generators) produces a
`SceneSpec`; `csm_ros.solver.data.model.build_model` turns it into device arrays. Nothing here
imports Warp or ROS. Units are SI: positions [m], masses [kg], velocities [m/s].
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class ClusterSet:
    """Cluster membership in CSR order (cluster -> members).

    Attributes:
        offsets: int64 [cluster_count + 1]; members of cluster c are
            ``particles[offsets[c]:offsets[c+1]]``.
        particles: int64 [membership_count], body-local particle indices.
        weights: float64 [membership_count], raw kernel weights w_ic > 0 (not normalised).
        neighbor_radius: radius h [m] of the clustering attempt that made these clusters (a
            failed attempt is retried with a larger one, ALGORITHM.md 4.6), or None when not
            known (the body's `ClusteringSpec.neighbor_radius` stands in). The reference_2016
            proxy spheres have this radius.
    """

    offsets: np.ndarray
    particles: np.ndarray
    weights: np.ndarray
    neighbor_radius: float | None = None

    @property
    def cluster_count(self) -> int:
        return len(self.offsets) - 1


@dataclass
class ClusteringSpec:
    """How to cluster a body (ALGORITHM.md section 4).

    Attributes:
        n_clusters: number of k-means seeds.
        neighbor_radius: clustering radius h [m]; a particle joins every cluster whose centre
            lies within h.
        kernel: weight kernel, one of ``invsq``, ``box``, ``poly6``, ``blend``.
        kernel_weight: blend constant beta of the ``blend`` kernel.
        algorithm: ``fuzzy`` (k-means seeding + weighted fuzzy iteration, the reference default),
            ``kmeans`` (k-means + one range query) or ``random``.
        blackhole: weight with which an uncovered particle attracts its nearest centre.
        max_iterations: cap on fuzzy iterations.
        n_clusters_max, neighbor_radius_max: caps for the 1.25x retry loop (None: unlimited
            up to an internal safety limit).
        seed: random seed; the clustering is deterministic for a given seed.
    """

    n_clusters: int = 1
    neighbor_radius: float = 0.1
    kernel: str = "invsq"
    kernel_weight: float = 2.0
    algorithm: str = "fuzzy"
    blackhole: float = 1.0
    max_iterations: int = 10000
    n_clusters_max: int | None = None
    neighbor_radius_max: float | None = None
    seed: int = 0


@dataclass
class BodySpec:
    """One deformable body: its particles and how they are clustered.

    Attributes:
        name: unique name within the scene.
        positions: float64 [n, 3] rest (= initial) positions [m].
        masses: float64 [n] particle masses [kg].
        velocity: initial velocity of every particle [m/s].
        clustering: parameters for `csm_ros.solver.topology.clustering.cluster_particles`.
        clusters: explicit clusters (body-local indices); when given, clustering is skipped and
            these are used exactly.
        material: per-body overrides of ``material.*`` / ``fracture.*`` parameters (dotted names).
    """

    name: str
    positions: np.ndarray
    masses: np.ndarray
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    clustering: ClusteringSpec = field(default_factory=ClusteringSpec)
    clusters: ClusterSet | None = None
    material: dict[str, Any] = field(default_factory=dict)


@dataclass
class StaticPlane:
    """Half-space obstacle: the allowed region is ``dot(normal, x) >= offset``.

    Attributes:
        normal: unit normal (3,) pointing into the allowed region.
        offset: signed distance of the plane from the origin along `normal` [m].
        name: optional name (interactions are addressable by name).
    """

    normal: tuple[float, float, float]
    offset: float
    name: str = ""


@dataclass
class SceneSpec:
    """A complete scene.

    Attributes:
        name: scene name.
        bodies: the deformable bodies (each clustered on its own).
        params: dotted parameter overrides (``"solver.dt": 0.01``), validated against
            `csm_ros.spec.params.PARAM_SPECS`.
        planes: static planes.
        interactions: further scripted interactions (moving / twisting / tilting / constraint
            planes, projectiles, cylinders), each a dict with a ``type`` key; used by the
            interactions stage.
        initial_stretch: per-axis scale applied to initial world positions after clustering.
        source: file the scene came from, if any.
        extra: settings without a solver parameter yet, passed through by the loaders (the
            reference JSON loader stores self-collision and re-clustering keys here, e.g.
            ``self_collisions``, ``collision_restitution``, ``min_clusters``).
    """

    name: str
    bodies: list[BodySpec]
    params: dict[str, Any] = field(default_factory=dict)
    planes: list[StaticPlane] = field(default_factory=list)
    interactions: list[dict[str, Any]] = field(default_factory=list)
    initial_stretch: tuple[float, float, float] = (1.0, 1.0, 1.0)
    source: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def particle_count(self) -> int:
        return int(sum(len(b.positions) for b in self.bodies))
