"""Synthetic bodies for the size sweep: a lattice bar of N particles in lattice clusters.

The bar is 4 x 1 x 1 [m]; particles sit on a cubic lattice of spacing ``(4 / N)^(1/3)`` [m], so
the count is close to (not exactly) N. Clusters come from `grid_clusters` with a cell of
about `particles_per_cluster` particles and a membership radius of one cell, which puts each
particle in about three clusters, like the fuzzy clustering of the reference scenes.
"""

from __future__ import annotations

import numpy as np

from csm_ros.solver.topology.clustering import grid_clusters
from csm_ros.spec.scene import BodySpec, SceneSpec

#: Bar extent [m].
BAR_SIZE = (4.0, 1.0, 1.0)
#: Mass of every particle [kg].
PARTICLE_MASS = 0.01


def lattice_bar(particles: int, size=BAR_SIZE) -> np.ndarray:
    """float64 [~particles, 3] lattice points [m] filling a box of `size` [m] centred at 0."""
    size = np.asarray(size, np.float64)
    spacing = (np.prod(size) / max(int(particles), 1)) ** (1.0 / 3.0)
    counts = np.maximum(np.rint(size / spacing).astype(int), 1)
    axes = [(np.arange(n) - (n - 1) / 2.0) * spacing for n in counts]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


def synthetic_scene(particles: int, *, particles_per_cluster: float = 200.0, params: dict | None = None,
                    name: str | None = None) -> SceneSpec:
    """A one-body scene of about `particles` lattice particles in clusters of about
    `particles_per_cluster` particles; `params` are scene parameter values (dotted names)."""
    pts = lattice_bar(particles)
    masses = np.full(len(pts), PARTICLE_MASS)
    cell = (np.prod(BAR_SIZE) * particles_per_cluster / len(pts)) ** (1.0 / 3.0)
    clusters = grid_clusters(pts, masses, cell, cell)
    return SceneSpec(name or f"synthetic_{len(pts)}", [BodySpec("bar", pts, masses, clusters=clusters)],
                     params=dict(params or {}))
